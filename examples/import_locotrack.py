"""Bring LocoTrack output in as ``tracks.npz`` (no model needed: the arrays are made up here).

LocoTrack (and TAPIR) return, for a video resized to 256 x 256:

- ``tracks``: (1, N, T, 2) positions as (x, y) in the resized video's pixels,
- ``occlusion`` and ``expected_dist``: (1, N, T) logits; a point is visible where
  ``(1 - sigmoid(occlusion)) * (1 - sigmoid(expected_dist)) > 0.5``,

for query points given as (t, y, x). Save those arrays (with the queries and the resized size) in
one ``.npz`` and :func:`tt_viz.io.importers.import_tracks` matches them to the session's
``landmarks.json`` and scales them back to the frames. On the command line, the same is
``tt-viz import-tracks FILE --format locotrack --session SESSION``.

Run::

    python examples/import_locotrack.py [--out DIR]   (default: out/example_locotrack)
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tt_viz.io.importers import import_tracks
from tt_viz.io.tracks import read_tracks, write_tracks
from tt_viz.synthetic import SceneConfig, make_session

MODEL_SIZE = (256, 256)  # (width, height) of the video LocoTrack saw


def locotrack_like_output(session, rng: np.random.Generator) -> dict[str, np.ndarray]:
    """What a LocoTrack run on ``session`` would save: its ground truth in LocoTrack's layout,
    in the 256 x 256 model space, with a little noise and the points in another order."""
    (w, h), (mw, mh) = session.size, MODEL_SIZE
    scale = np.array([mw / w, mh / h])
    xy = session.tracks.xy * scale + rng.normal(0.0, 0.1, session.tracks.xy.shape)  # (T, N, 2)
    order = rng.permutation(xy.shape[1])  # the model need not keep the annotation's order
    xy, visible = xy[:, order], session.tracks.visible[:, order]
    q = session.annotation.frame
    return {
        "tracks": xy.transpose(1, 0, 2)[None].astype(np.float32),  # (1, N, T, 2), (x, y)
        "occlusion": np.where(visible, -4.0, 4.0).T[None].astype(np.float32),  # (1, N, T)
        "expected_dist": np.full((1, *visible.T.shape), -3.0, np.float32),  # (1, N, T)
        # Queries as LocoTrack takes them: (t, y, x), in model pixels.
        "queries": np.column_stack([np.full(len(order), q), xy[q, :, ::-1]]).astype(np.float32),
        "video_size": np.array(MODEL_SIZE),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument(
        "--out", type=Path, default=Path("out/example_locotrack"), help="folder for the files"
    )
    args = ap.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)

    session = make_session(0, config=SceneConfig(n_frames=40))
    arrays = locotrack_like_output(session, np.random.default_rng(0))
    raw = out / "locotrack_output.npz"
    np.savez(raw, **arrays)
    print(
        f"LocoTrack-style output: {raw} ({', '.join(f'{k} {v.shape}' for k, v in arrays.items())})"
    )

    tracks = import_tracks(
        raw,
        "locotrack",
        session.annotation,
        frame_size=session.size,  # the file's video_size says what to scale from
        n_frames=session.n_frames,
    )
    path = out / "tracks.npz"
    write_tracks(path, tracks)
    back = read_tracks(path)
    err = np.linalg.norm(back.xy - session.tracks.xy, axis=-1)
    agree = (back.visible == session.tracks.visible).mean()
    print(
        f"wrote {path}: {back.n_frames} frames x {len(back.ids)} landmarks, ids {back.ids[:3]}..."
    )
    print(
        f"against the ground truth: median {np.median(err):.2f} px, visibility agrees {agree:.1%}"
    )


if __name__ == "__main__":
    main()
