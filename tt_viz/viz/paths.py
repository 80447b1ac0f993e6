"""Entity paths of a tt-viz recording, in one place (logging modules, blueprint and tests).

The tree (``<s>`` a session, ``<r>`` a region, ``<q>`` a quantity, ``<f>`` a task frame,
``<kind>`` an error: position_px or angle_deg)::

    run/readme, run/summary, run/metrics            text: what is where, the run, metrics (JSON)
    run/legend                                       text: what each colour and mark means
    run/sessions/<s>                                 text: the session's split, what it has and
                                                     what it lacks (no tool, no model)
    sessions/<s>                                     3D root = the image plane (x right, y down)
    sessions/<s>/video                               H.264 VideoStream, one sample per frame
    sessions/<s>/video/landmarks                     tracked landmarks, coloured by confidence
                                                     (class = region / tool part; hidden ones
                                                     transparent)
    sessions/<s>/video/landmarks/trails              each landmark's last frames
    sessions/<s>/video/landmarks/lost                hidden landmarks as hollow circles at their
                                                     estimated positions
    sessions/<s>/video/regions/<r>                   the region's 1σ and 2σ ellipses and its mean
                                                     (grey where the Gaussian is carried:
                                                     unreliable): Ellipses2D and a point at the
                                                     origin under a per-frame Transform3D (the
                                                     mean, the covariance's principal axes)
    sessions/<s>/video/reference_frame               PCA frame: e1, e2 scaled by the spreads
    sessions/<s>/video/layout                        the regions' layout (the session's own or
                                                     the one shared by the sessions) mapped
                                                     onto the frame by its similarity: a closed
                                                     polygon through the regions in order
    sessions/<s>/video/tool/observed                 tracked tool pose (arrow along the shaft, tip)
    sessions/<s>/video/tool/observed/path            its whole trajectory (static)
    sessions/<s>/video/tool/predicted                GMR tool pose (arrow, tip)
    sessions/<s>/video/tool/predicted/covariance     1σ and 2σ of the predicted position
                                                     (Ellipses2D under a per-frame Transform3D)
    sessions/<s>/video/tool/predicted/frames         each task frame's prediction before fusion
    sessions/<s>/video/tool/predicted/path           the whole predicted trajectory (static)
    sessions/<s>/video/tool/predicted_online/h<K>    online prediction K frames ahead (arrow, tip)
    sessions/<s>/video/tool/predicted_online/h<K>/covariance   its 1σ and 2σ position ellipses
    sessions/<s>/video                               (with depth) also the camera: a Pinhole, so
                                                     the video is its image in the 3D view too
    sessions/<s>/camera_space/surface                (with depth) the tissue's coloured point cloud
    sessions/<s>/camera_space/landmarks              landmarks lifted onto the depth surface
    sessions/<s>/camera_space/regions                the regions' 3D Gaussians as 1σ ellipsoids
    sessions/<s>/camera_space/tissue_frame           3D tissue frame: e1, e2 and the normal n
    sessions/<s>/camera_space/tool                   tool shaft and tip in 3D (line strip, tip)
    sessions/<s>/camera_space/predicted_contact      predicted tip put on the tissue surface
    sessions/<s>/region_means                        region means in 3D (z = 0)
    sessions/<s>/tissue_frame                        Transform3D image -> tissue reference frame
    sessions/<s>/tissue_frame/tool                   Transform3D tissue frame -> observed tool
    sessions/<s>/tissue_frame/tool_predicted         Transform3D tissue frame -> predicted tool
    model/<f>/components                          TP-GMM components over (x, y, t)
    model/<f>/orientation                         each component's mean direction
    model/<f>/data                                training samples in that task frame
    model/<f>/gmr                                 GMR mean trajectory in that task frame
    plots/<s>/<q>/observed                          q in x, y, angle (px, px, degrees)
    plots/<s>/<q>/gmr                                the GMR mean, +2σ and −2σ: three series
    plots/<s>/<q>/online_h<K>                       the online prediction K frames ahead
    plots/<s>/phase/time|online_h<K>                 normalised time and the online phase the
                                                     frame was predicted at (model time)
    plots/<s>/error/position_px/train|test, plots/<s>/error/angle_deg/train|test
    plots/<s>/error/<kind>/online_h<K>               the online prediction's errors (scored frames)
    plots/<s>/regions/visible_points|reliable        per region (one series each): its visible
                                                     landmarks per frame, and 1 where its Gaussian
                                                     is valid, 0 where carried
    plots/model_selection/<score>/<series>           model selection: score heldout_ll (nats per
                                                     frame) or bic over the ``n_components``
                                                     timeline; series ``reg_<level>`` (the K grid
                                                     of the chosen frames), ``frames/<set>`` (the
                                                     task-frame sets compared at one K)
    plots/<s>/contact/distance|threshold|contact     (with depth) the tip's distance from the
                                                     tissue surface (scene units), the contact
                                                     threshold, the frames in contact (markers)
    plots/<s>/frame                                  three series: the reference frame's
                                                     conditioning per frame (0 isotropic layout, 1
                                                     collinear), the threshold below which PCA
                                                     axes are not used, and the region means' RMS
                                                     distance from the mapped layout, px
"""

from __future__ import annotations

import rerun as rr

__all__ = [
    "CAMERA_SPACE",
    "CAMERA_SPACE_PARTS",
    "CONTACT_SERIES",
    "FRAME_SERIES",
    "GMR_SERIES",
    "LEGEND",
    "METRICS",
    "MODEL",
    "MODEL_PARTS",
    "MODEL_SELECTION",
    "PLOTS",
    "QUANTITIES",
    "README",
    "REGION_SERIES",
    "RUN",
    "SELECTION_SCORES",
    "SESSIONS",
    "SUMMARY",
    "TISSUE",
    "camera_space",
    "camera_space_part",
    "contact_plot",
    "contact_plots",
    "error_plot",
    "error_plots",
    "frame_plots",
    "gmr_plot",
    "landmarks",
    "layout",
    "lost",
    "model",
    "model_part",
    "online_covariance",
    "online_series",
    "part",
    "phase_plot",
    "plot",
    "plots",
    "quantity_plots",
    "reference_frame",
    "region",
    "region_means_3d",
    "region_plot",
    "region_plots",
    "selection_plot",
    "session",
    "session_note",
    "tissue_frame",
    "tool",
    "tool_3d",
    "tool_covariance",
    "tool_frames",
    "tool_online",
    "tool_path",
    "trails",
    "video",
]


RUN = "run"
README = "run/readme"
SUMMARY = "run/summary"
METRICS = "run/metrics"
TISSUE = "run/tissue"  # a tissue-only run's summary (JSON), in place of run/metrics
LEGEND = "run/legend"
MODEL = "model"
PLOTS = "plots"
SESSIONS = "sessions"
QUANTITIES = ("x", "y", "angle")
GMR_SERIES = ("gmr_mean", "gmr_upper", "gmr_lower")
"""The scalars of a row of ``plots/<s>/<q>/gmr``, in order."""


def part(name: str) -> str:
    """One entity-path part, escaped (session and region names may hold spaces or slashes)."""
    return rr.escape_entity_path_part(name)


def session_note(name: str) -> str:
    """``run/sessions/<s>``: the session's note (split, what exists in it, what does not)."""
    return f"{RUN}/sessions/{part(name)}"


def session(name: str) -> str:
    return f"{SESSIONS}/{part(name)}"


def video(name: str) -> str:
    return f"{session(name)}/video"


def landmarks(name: str) -> str:
    return f"{video(name)}/landmarks"


def trails(name: str) -> str:
    return f"{landmarks(name)}/trails"


def lost(name: str) -> str:
    """Hidden landmarks, drawn hollow."""
    return f"{landmarks(name)}/lost"


def region(name: str, region_name: str) -> str:
    return f"{video(name)}/regions/{part(region_name)}"


def reference_frame(name: str) -> str:
    return f"{video(name)}/reference_frame"


def layout(name: str) -> str:
    return f"{video(name)}/layout"


def tool(name: str, which: str) -> str:
    """``which`` is ``observed`` or ``predicted``."""
    return f"{video(name)}/tool/{which}"


def online_series(horizon: int) -> str:
    """Series name of the online prediction ``horizon`` frames ahead: ``online_h<K>``."""
    return f"online_h{int(horizon)}"


def tool_online(name: str, horizon: int) -> str:
    """``sessions/<s>/video/tool/predicted_online/h<K>``."""
    return f"{video(name)}/tool/predicted_online/h{int(horizon)}"


def phase_plot(name: str, series: str) -> str:
    """``plots/<s>/phase/<series>``; series ``time`` or ``online_h<K>``."""
    return f"{plots(name)}/phase/{series}"


def region_means_3d(name: str) -> str:
    return f"{session(name)}/region_means"


def tissue_frame(name: str) -> str:
    return f"{session(name)}/tissue_frame"


def tool_3d(name: str, which: str) -> str:
    """The tool's 3D frame under the tissue frame: ``tool`` (observed) or ``tool_predicted``."""
    return f"{tissue_frame(name)}/{'tool' if which == 'observed' else 'tool_predicted'}"


def model(task_frame: str) -> str:
    return f"{MODEL}/{part(task_frame)}"


def plots(name: str) -> str:
    return f"{PLOTS}/{part(name)}"


def plot(name: str, quantity: str, series: str) -> str:
    """``plots/<s>/<quantity>/<series>``; quantity ``x``, ``y``, ``angle``."""
    return f"{quantity_plots(name, quantity)}/{series}"


REGION_SERIES = ("visible_points", "reliable")


def region_plots(name: str) -> str:
    return f"{plots(name)}/regions"


def region_plot(name: str, series: str) -> str:
    """``plots/<s>/regions/<series>``; series ``visible_points`` or ``reliable``, one scalar
    per region a row (the regions in their order)."""
    return f"{region_plots(name)}/{series}"


FRAME_SERIES = ("conditioning", "threshold", "residual")
"""The scalars of a row of ``plots/<s>/frame``, in order (no residual without a layout)."""


def frame_plots(name: str) -> str:
    """``plots/<s>/frame``: how well the region layout defines the reference frame, one entity
    of the series :data:`FRAME_SERIES`."""
    return f"{plots(name)}/frame"


def gmr_plot(name: str, quantity: str) -> str:
    """``plots/<s>/<quantity>/gmr``: the GMR mean and ±2σ bands, three scalars a row
    (:data:`GMR_SERIES`)."""
    return f"{quantity_plots(name, quantity)}/gmr"


def error_plot(name: str, kind: str, split: str) -> str:
    """``plots/<s>/error/<kind>/<split>``; kind ``position_px`` or ``angle_deg``."""
    return f"{error_plots(name)}/{kind}/{split}"


MODEL_SELECTION = f"{PLOTS}/model_selection"
SELECTION_SCORES = ("heldout_ll", "bic")


def selection_plot(score: str, series: str) -> str:
    """``plots/model_selection/<score>/<series>``; score ``heldout_ll`` or ``bic``; series
    ``reg_<level>`` or ``frames/<set>`` (parts escaped)."""
    parts = "/".join(part(p) for p in series.split("/", 1))
    return f"{MODEL_SELECTION}/{score}/{parts}"


def tool_path(name: str, which: str) -> str:
    """The whole observed or predicted trajectory (static): ``.../tool/<which>/path``."""
    return f"{tool(name, which)}/path"


def tool_covariance(name: str) -> str:
    """1σ and 2σ ellipses of the predicted position: ``.../tool/predicted/covariance``."""
    return f"{tool(name, 'predicted')}/covariance"


def tool_frames(name: str) -> str:
    """Each task frame's prediction before fusion: ``.../tool/predicted/frames``."""
    return f"{tool(name, 'predicted')}/frames"


def online_covariance(name: str, horizon: int) -> str:
    """The online prediction's position ellipses: ``.../predicted_online/h<K>/covariance``."""
    return f"{tool_online(name, horizon)}/covariance"


MODEL_PARTS = ("components", "orientation", "data", "gmr")


def model_part(task_frame: str, what: str) -> str:
    """``model/<f>/<what>``; what in :data:`MODEL_PARTS`."""
    return f"{model(task_frame)}/{what}"


def quantity_plots(name: str, quantity: str) -> str:
    """``plots/<s>/<quantity>``: the series of one quantity (x, y, angle)."""
    return f"{plots(name)}/{quantity}"


def error_plots(name: str) -> str:
    """``plots/<s>/error``: the per-frame errors."""
    return f"{plots(name)}/error"


CAMERA_SPACE = "camera_space"
"""The child of ``sessions/<s>`` holding a session's 3D camera-space entities."""
CAMERA_SPACE_PARTS = (
    "surface",
    "landmarks",
    "regions",
    "tissue_frame",
    "tool",
    "predicted_contact",
)
CONTACT_SERIES = ("distance", "threshold", "contact")


def camera_space(name: str) -> str:
    """``sessions/<s>/camera_space``: a session with depth in 3D camera space (OpenCV axes, the
    scene's unit); the camera itself is the Pinhole at :func:`video`."""
    return f"{session(name)}/{CAMERA_SPACE}"


def camera_space_part(name: str, what: str) -> str:
    """``sessions/<s>/camera_space/<what>``; what in :data:`CAMERA_SPACE_PARTS`."""
    return f"{camera_space(name)}/{what}"


def contact_plots(name: str) -> str:
    """``plots/<s>/contact``: the tool tip's distance from the tissue surface."""
    return f"{plots(name)}/contact"


def contact_plot(name: str, series: str) -> str:
    """``plots/<s>/contact/<series>``; series in :data:`CONTACT_SERIES`."""
    return f"{contact_plots(name)}/{series}"
