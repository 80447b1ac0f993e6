"""tt-viz as a new user gets it, on foreign scenes, against an independent plain model.

Run by hand: ``python benchmarks/bench_foreign.py [--sessions 5] [--seed 0] [--data DIR]
[--quick]``. The sessions come from ``benchmarks/foreign_scenes.py`` (a generator that shares
no code with ``tt_viz.synthetic``: the tool defined in the tissue's own coordinates, the tissue
moving by a similarity with local non-rigid bumps that differ per frame and per session, paces
within +-6 %), written to a temporary folder, or read from ``--data DIR`` (``DIR/s0`` ...; made
there first if it has none).

tt-viz is run through its command line, exactly as a user would (``tt-viz run ... -q``), and
read back from ``OUT/metrics.json``. The plain reference and the naive online rule are written
here, with numpy and scikit-learn only (none of tt-viz's model code), and scored on the same
folds:

1. Leave one session out, ground-truth tracks (``--use-tracks``): tt-viz's default,
   ``--no-average``, ``--task-frames tissue --scale --no-select``, ``--no-select``; per held-out
   session and the mean; test/train ratio.
2. The same, default only, with tt-viz's own tracking (no ``--use-tracks``).
3. The paper's protocol: each session alone, its last 28 frames held out (``--test-frames 28``).
4. Online, 10 frames ahead (``--horizon 10``), beside the offline figure and the naive rule.
5. The tissue frame's orientation against the true tissue rotation (``truth.npz``): each
   session's mean offset, for the per-frame PCA frame and for tt-viz's own frame (through the
   library, the session held out as ``tt-viz run`` holds it out); the spread of the offsets
   across sessions is what issue 21 is about.

It ends with ``[ok]`` / ``[MISSED]`` for issue 21's targets and the total time.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sklearn.mixture import GaussianMixture

HERE = Path(__file__).resolve().parent
HORIZON = 10
PAPER_TEST_FRAMES = 28


def _generator():
    spec = importlib.util.spec_from_file_location("foreign_scenes", HERE / "foreign_scenes.py")
    mod = importlib.util.module_from_spec(spec)
    sys.modules["foreign_scenes"] = mod
    spec.loader.exec_module(mod)
    return mod


def tt_viz_command() -> list[str]:
    """``tt-viz`` beside this Python (the venv's), else ``python -m tt_viz``."""
    exe = Path(sys.executable).parent / "tt-viz"
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "tt_viz"]


# --- the session files, read without tt-viz ---------------------------------------------------


@dataclass
class Data:
    name: str
    folder: Path
    xy: np.ndarray  # (T, N, 2)
    visible: np.ndarray  # (T, N)
    roles: list[str]
    clusters: list[str | None]
    rotation: np.ndarray  # (T,) true tissue rotation

    @property
    def n_frames(self) -> int:
        return self.xy.shape[0]


def load(folder: Path) -> Data:
    ann = json.loads((folder / "landmarks.json").read_text())["landmarks"]
    with np.load(folder / "tracks.npz") as f:
        pos = {str(i): k for k, i in enumerate(f["ids"])}
        order = [pos[lm["id"]] for lm in ann]
        xy, visible = f["xy"][:, order].astype(float), f["visible"][:, order].astype(bool)
    with np.load(folder / "truth.npz") as f:
        rotation = f["rotation"].astype(float)
    return Data(
        folder.name,
        folder,
        xy,
        visible,
        [lm["role"] for lm in ann],
        [lm.get("cluster") for lm in ann],
        rotation,
    )


# --- the plain reference: per-frame PCA similarity frame, sklearn GMM, GMR ------------------


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def pca_frame(d: Data) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """origin (T, 2), angle (T,), scale (T,) of the per-frame PCA frame of the region means
    (visible points of each cluster; all its points where none is visible)."""
    names = sorted({c for c in d.clusters if c is not None})
    means = []
    for c in names:
        idx = [i for i, ci in enumerate(d.clusters) if ci == c]
        w = d.visible[:, idx].astype(float)
        w[w.sum(1) == 0] = 1.0
        means.append(np.einsum("tn,tnd->td", w, d.xy[:, idx]) / w.sum(1)[:, None])
    m = np.stack(means, 1)  # (T, R, 2)
    origin = m.mean(1)
    dev = m - origin[:, None]
    _, vecs = np.linalg.eigh(np.einsum("tri,trj->tij", dev, dev))
    e1 = vecs[:, :, 1]  # largest eigenvalue's axis
    rank = np.arange(len(names)) - (len(names) - 1) / 2  # "towards later regions"
    if rank @ (dev[0] @ e1[0]) < 0:
        e1[0] = -e1[0]
    for k in range(1, len(e1)):  # sign continuity
        if e1[k] @ e1[k - 1] < 0:
            e1[k] = -e1[k]
    scale = np.sqrt((dev**2).sum(-1).mean(1))
    return origin, np.arctan2(e1[:, 1], e1[:, 0]), scale


def tool_pose(d: Data) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """tip (T, 2), angle (T,) (shaft centroid to tip), seen (T,)."""
    tip = d.roles.index("tool_tip")
    shaft = [i for i, r in enumerate(d.roles) if r == "tool_shaft"]
    w = d.visible[:, shaft].astype(float)
    centroid = np.einsum("ts,tsd->td", w, d.xy[:, shaft]) / np.maximum(w.sum(1), 1)[:, None]
    v = d.xy[:, tip] - centroid
    seen = d.visible[:, tip] & (w.sum(1) > 0)
    return d.xy[:, tip], np.arctan2(v[:, 1], v[:, 0]), seen


def local_pose(d: Data) -> tuple[np.ndarray, np.ndarray]:
    """Samples (T, 5) [t, x, y, cos, sin] of the tool in the PCA frame (x, y / scale), seen."""
    (o, phi, s), (tip, ang, seen) = pca_frame(d), tool_pose(d)
    c, sn = np.cos(phi), np.sin(phi)
    r = tip - o
    x, y = (c * r[:, 0] + sn * r[:, 1]) / s, (-sn * r[:, 0] + c * r[:, 1]) / s
    t = np.arange(d.n_frames) / (d.n_frames - 1)
    a = ang - phi
    return np.column_stack([t, x, y, np.cos(a), np.sin(a)]), seen


def to_image(d: Data, local: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Local poses (T, 4) [x, y, cos, sin] in d's PCA frame -> image tip (T, 2), angle (T,)."""
    o, phi, s = pca_frame(d)
    c, sn = np.cos(phi), np.sin(phi)
    x, y = local[:, 0] * s, local[:, 1] * s
    tip = o + np.column_stack([c * x - sn * y, sn * x + c * y])
    return tip, np.arctan2(local[:, 3], local[:, 2]) + phi


def fit_plain(samples: list[np.ndarray]) -> GaussianMixture:
    gmm = GaussianMixture(8, covariance_type="full", reg_covar=1e-6, random_state=0)
    return gmm.fit(np.concatenate(samples))


def gmr(gmm: GaussianMixture, t: np.ndarray) -> np.ndarray:
    """E[x, y, cos, sin | t] (T, 4): responsibilities h_k(t) ~ pi_k N(t; mu_kt, S_ktt), each
    component's conditional mean mu_ko + S_kot / S_ktt (t - mu_kt)."""
    mu, cov, w = gmm.means_, gmm.covariances_, gmm.weights_
    mt, st = mu[:, 0], cov[:, 0, 0]
    logp = np.log(w) - 0.5 * np.log(2 * np.pi * st) - 0.5 * (t[:, None] - mt) ** 2 / st
    h = np.exp(logp - logp.max(1, keepdims=True))
    h /= h.sum(1, keepdims=True)
    cond = mu[None, :, 1:] + cov[None, :, 1:, 0] / st[None, :, None] * (t[:, None] - mt)[..., None]
    return np.einsum("tk,tkd->td", h, cond)


def errors(d: Data, tip: np.ndarray, ang: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position px and angle deg per frame, NaN where the tool is not seen."""
    true_tip, true_ang, seen = tool_pose(d)
    pos = np.linalg.norm(tip - true_tip, axis=1)
    deg = np.degrees(np.abs(wrap(ang - true_ang)))
    return np.where(seen, pos, np.nan), np.where(seen, deg, np.nan)


def plain_predict(gmm: GaussianMixture, d: Data) -> tuple[np.ndarray, np.ndarray]:
    return to_image(d, gmr(gmm, np.arange(d.n_frames) / (d.n_frames - 1)))


def plain_loso(data: list[Data], h: int) -> dict:
    train = [d for i, d in enumerate(data) if i != h]
    gmm = fit_plain([s[seen] for s, seen in map(local_pose, train)])
    tr = [errors(d, *plain_predict(gmm, d)) for d in train]
    te = errors(data[h], *plain_predict(gmm, data[h]))
    return {
        "train": (np.nanmean(np.concatenate([p for p, _ in tr])),
                  np.nanmean(np.concatenate([a for _, a in tr]))),
        "test": (np.nanmean(te[0]), np.nanmean(te[1])),
        "gmm": gmm,
    }  # fmt: skip


def plain_paper(d: Data, n_test: int) -> dict:
    """Fit on the session's first frames, test on its last ``n_test``."""
    s, seen = local_pose(d)
    fit = seen & (np.arange(d.n_frames) < d.n_frames - n_test)
    pos, deg = errors(d, *plain_predict(fit_plain([s[fit]]), d))
    return {
        "train": (float(np.nanmean(pos[:-n_test])), float(np.nanmean(deg[:-n_test]))),
        "test": (float(np.nanmean(pos[-n_test:])), float(np.nanmean(deg[-n_test:]))),
    }


def naive_online(data: list[Data], h: int, offline_gmm: GaussianMixture, k_ahead: int) -> float:
    """The training sessions' mean trajectory m (at each normalised time) of the pose in the
    PCA frame; frame f: the pose seen at f-K (in f-K's frame), the nearest point j of m
    (position, and direction at a quarter of the weight), prediction = that pose + m[j+K] -
    m[j], mapped with frame f. Frames before K: the plain offline prediction. Mean test px."""
    d = data[h]
    T = d.n_frames
    tq = np.arange(T) / (T - 1)
    tracks = []
    for s in (local_pose(x)[0] for i, x in enumerate(data) if i != h):
        tracks.append(np.column_stack([np.interp(tq, s[:, 0], s[:, j]) for j in range(1, 5)]))
    m = np.mean(tracks, 0)  # (T, 4) x, y, cos, sin
    m_ang = np.unwrap(np.arctan2(m[:, 3], m[:, 2]))
    obs, seen = local_pose(d)
    obs_ang = np.arctan2(obs[:, 4], obs[:, 3])
    local = np.full((T, 4), np.nan)
    local[:k_ahead] = gmr(offline_gmm, tq[:k_ahead])
    for f in range(k_ahead, T):
        g = f - k_ahead
        while g > 0 and not seen[g]:
            g -= 1
        p = obs[g, 1:]
        cost = ((m[:, :2] - p[:2]) ** 2).sum(1) + 0.25 * ((m[:, 2:] - p[2:]) ** 2).sum(1)
        j = int(np.argmin(cost))
        j2 = min(j + (f - g), T - 1)
        xy = p[:2] + m[j2, :2] - m[j, :2]
        a = obs_ang[g] + m_ang[j2] - m_ang[j]
        local[f] = [xy[0], xy[1], np.cos(a), np.sin(a)]
    pos, _ = errors(d, *to_image(d, local))
    return float(np.nanmean(pos))


# --- tt-viz, through its command line and its library -----------------------------------------


def tt_viz_run(sessions: list[Path], test: list[Path], extra: list[str], out: Path) -> dict:
    """``tt-viz run`` as a user types it; its metrics.json, or {} (said so) where it fails."""
    cmd = [*tt_viz_command(), "run", *map(str, sessions)]
    for s in test:
        cmd += ["--test", str(s)]
    cmd += [*extra, "--out", str(out), "-q"]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = (proc.stderr or proc.stdout).strip().splitlines()[-3:]
        print(f"  [error] {' '.join(cmd[1:])}: exit {proc.returncode}: {' | '.join(tail)}")
        return {}
    return json.loads((out / "metrics.json").read_text())


def figure(m: dict, split: str, key: str) -> float:
    """metrics.json's split figure, NaN for a failed run or a split with none."""
    v = m.get(split, {}).get(key) if m else None
    return float("nan") if v is None else float(v)


def tt_viz_frame_angles(folders: list[Path], h: int, tracks_dir: Path | None = None):
    """tt-viz's tissue frame angle (T,) of session h, held out, the others training, as
    ``tt-viz run`` builds it; tracks from the folders' tracks.npz, or ``tracks_dir/NAME.npz``."""
    from tt_viz.io.session import load_session
    from tt_viz.io.tracks import read_tracks
    from tt_viz.learn.estimator import ToolTissueModel
    from tt_viz.pipeline import run_pipeline
    from tt_viz.records import SessionInput, Settings

    inputs = []
    for i, f in enumerate(folders):
        s = load_session(f)
        if tracks_dir is None:
            tracks = s.read_tracks()
        else:
            tracks = read_tracks(tracks_dir / f"{s.name}.npz").select(s.annotation.ids)
        inputs.append(SessionInput.from_session(s, held_out=i == h, tracks=tracks))
    run = run_pipeline(inputs, ToolTissueModel(1), Settings())
    return run.sessions[h].tissue_frames.angle


def circ_mean(a) -> float:
    return float(np.angle(np.mean(np.exp(1j * np.asarray(a)))))


def offsets_line(label: str, offs: list[float]) -> str:
    deg = np.degrees(offs)
    centred = np.degrees(wrap(np.asarray(offs) - circ_mean(offs)))
    return (
        f"  {label:42s}"
        + "".join(f"{x:8.2f}" for x in deg)
        + f"   spread {np.ptp(centred):5.2f}°  std {centred.std():5.2f}°"
    )


# --- tables --------------------------------------------------------------------------------


def fmt(p: float, a: float) -> str:
    return f"{p:6.2f} / {a:4.2f}"


def table(title: str, names: list[str], rows: list[tuple[str, list, tuple | None]]) -> None:
    """rows: (label, per-session (px, deg), (train px, train deg) or None)."""
    print(f"\n{title}")
    print(f"  {'':42s}" + "".join(f"{n:>15s}" for n in names) + f"{'mean':>15s}   test/train")
    for label, per, train in rows:
        mp, ma = np.mean([p for p, _ in per]), np.mean([a for _, a in per])
        ratio = f"{mp / train[0]:8.2f}" if train else ""
        print(f"  {label:42s}" + "".join(f"{fmt(*x):>15s}" for x in per) + f"{fmt(mp, ma):>15s}"
              + ratio)  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sessions", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data", type=Path, help="session folder parent to reuse (made if empty)")
    ap.add_argument("--quick", action="store_true", help="default and plain only (no variants)")
    args = ap.parse_args()
    sys.stdout.reconfigure(line_buffering=True)  # each table as it is done, also into a log
    start = time.perf_counter()
    tmp = Path(tempfile.mkdtemp(prefix="bench_foreign_"))
    try:
        root = args.data if args.data is not None else tmp / "data"
        folders = [root / f"s{i}" for i in range(args.sessions)]
        if not all((f / "truth.npz").is_file() for f in folders):
            t0 = time.perf_counter()
            _generator().write_sessions(root, args.sessions, args.seed)
            print(f"generated {args.sessions} sessions (seed {args.seed}) in "
                  f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
        run(folders, tmp / "runs", args.quick)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"\ntotal {time.perf_counter() - start:.0f} s")


def run(folders: list[Path], runs: Path, quick: bool) -> None:
    data = [load(f) for f in folders]
    names = [d.name for d in data]
    n = len(data)
    variants = {"tt-viz default": ["--use-tracks", "--horizon", str(HORIZON)]}
    if not quick:
        variants |= {
            "--no-average": ["--use-tracks", "--no-average"],
            "--task-frames tissue --scale --no-select": [
                "--use-tracks", "--task-frames", "tissue", "--scale", "--no-select"
            ],
            "--no-select": ["--use-tracks", "--no-select"],
        }  # fmt: skip
    last = [time.perf_counter()]

    def lap() -> str:
        """Seconds since the last lap, as "(N s)"."""
        now = time.perf_counter()
        took, last[0] = now - last[0], now
        return f"({took:.0f} s)"

    cli: dict[str, list[dict]] = {v: [] for v in variants}
    own: list[dict] = []
    for h in range(n):
        train = [f for i, f in enumerate(folders) if i != h]
        for v, extra in variants.items():
            out = runs / f"{v.replace(' ', '_').strip('-')}_{h}"
            cli[v].append(tt_viz_run(train, [folders[h]], extra, out))
        own.append(tt_viz_run(train, [folders[h]], [], runs / f"own_{h}"))
    plain = [plain_loso(data, h) for h in range(n)]

    def per(ms: list[dict]) -> list[tuple[float, float]]:
        return [(figure(m, "test", "position_px"), figure(m, "test", "angle_deg")) for m in ms]

    def train_mean(ms: list[dict]) -> tuple[float, float]:
        return (float(np.mean([figure(m, "train", "position_px") for m in ms])),
                float(np.mean([figure(m, "train", "angle_deg") for m in ms])))  # fmt: skip

    rows = [(v, per(ms), train_mean(ms)) for v, ms in cli.items()]
    plain_train = tuple(np.mean([p["train"] for p in plain], 0))
    rows.append(("plain (sklearn GMM 8 + GMR, PCA)", [p["test"] for p in plain], plain_train))
    table("Leave one session out, ground-truth tracks: test px / deg per held-out session "
          f"{lap()} (with the own-tracking runs)", names, rows)  # fmt: skip
    print(f"  (tt-viz default ran with --horizon {HORIZON}: the online table's run; the offline "
          "figures are its own)")  # fmt: skip
    table("Leave one session out, tt-viz's own tracking (no --use-tracks)", names,
          [("tt-viz default", per(own), train_mean(own))])  # fmt: skip

    paper = [
        tt_viz_run([f], [], ["--use-tracks", "--test-frames", str(PAPER_TEST_FRAMES)],
                   runs / f"paper_{i}")
        for i, f in enumerate(folders)
    ]  # fmt: skip
    plain_paper_runs = [plain_paper(d, PAPER_TEST_FRAMES) for d in data]
    plain_p = [p["test"] for p in plain_paper_runs]
    plain_p_train = tuple(np.mean([p["train"] for p in plain_paper_runs], 0))
    table(f"Paper's protocol: each session alone, last {PAPER_TEST_FRAMES} frames held out "
          f"(ground-truth tracks) {lap()}", names,
          [("tt-viz default", per(paper), train_mean(paper)),
           ("plain (sklearn GMM 8 + GMR, PCA)", plain_p, plain_p_train)])  # fmt: skip

    default = cli["tt-viz default"]
    on = [figure(m.get("online", {}).get("horizons", {}).get(str(HORIZON), {}), "test",
                 "position_px") for m in default]  # fmt: skip
    off = [figure(m, "test", "position_px") for m in default]
    naive = [naive_online(data, h, plain[h]["gmm"], HORIZON) for h in range(n)]
    print(f"\nOnline, {HORIZON} frames ahead, leave one session out: test px per held-out session")
    for label, vals in (("tt-viz offline (same run)", off), (f"tt-viz --horizon {HORIZON}", on),
                        ("naive rule (nearest mean point)", naive)):  # fmt: skip
        print(
            f"  {label:42s}" + "".join(f"{x:8.2f}" for x in vals) + f"   mean {np.mean(vals):.2f}"
        )
    print(f"  offline / online: {np.mean(off) / np.mean(on):.2f}x")

    print("\nTissue frame orientation: per-session mean (frame angle - true tissue rotation), deg")
    print(f"  {'':42s}" + "".join(f"{x:>8s}" for x in names))
    pca_offs = [circ_mean(wrap(pca_frame(d)[1] - d.rotation)) for d in data]
    ttv_offs = [
        circ_mean(wrap(tt_viz_frame_angles(folders, h) - data[h].rotation)) for h in range(n)
    ]
    own_offs = [
        circ_mean(wrap(tt_viz_frame_angles(folders, h, runs / f"own_{h}" / "tracks")
                       - data[h].rotation))
        if own[h] else float("nan")
        for h in range(n)
    ]  # fmt: skip
    print(offsets_line("per-frame PCA of the region means", pca_offs))
    print(offsets_line("tt-viz's frame (ground-truth tracks)", ttv_offs))
    print(offsets_line("tt-viz's frame (its own tracks)", own_offs))
    print(f"  {lap()}")

    d_pos, d_ang = np.mean(per(cli["tt-viz default"]), 0)
    p_pos, p_ang = np.mean([p["test"] for p in plain], 0)
    ratio = d_pos / train_mean(cli["tt-viz default"])[0]
    o_pos, o_ang = np.mean(per(own), 0)
    pp_pos, pp_ang = np.mean(per(paper), 0)
    pl_pos, pl_ang = np.mean(plain_p, 0)
    checks = [
        (f"default no worse than plain, position ({d_pos:.2f} vs {p_pos:.2f} px)", d_pos <= p_pos),
        (f"default no worse than plain, angle ({d_ang:.2f} vs {p_ang:.2f}°)", d_ang <= p_ang),
        (f"default test/train <= 1.5 ({ratio:.2f})", ratio <= 1.5),
        (f"own tracking <= 10 px ({o_pos:.2f})", o_pos <= 10.0),
        (f"own tracking <= 2.5° ({o_ang:.2f})", o_ang <= 2.5),
        (f"paper protocol no worse than plain, position ({pp_pos:.2f} vs {pl_pos:.2f} px)",
         pp_pos <= pl_pos),
        (f"paper protocol no worse than plain, angle ({pp_ang:.2f} vs {pl_ang:.2f}°)",
         pp_ang <= pl_ang),
        (f"online K={HORIZON} <= 4.0 px ({np.mean(on):.2f})", np.mean(on) <= 4.0),
        (f"online K={HORIZON} >= 2x better than offline ({np.mean(off) / np.mean(on):.2f}x)",
         np.mean(off) >= 2 * np.mean(on)),
        (f"(extra) online K={HORIZON} no worse than the naive rule ({np.mean(on):.2f} vs "
         f"{np.mean(naive):.2f} px)", np.mean(on) <= np.mean(naive)),
    ]  # fmt: skip
    print("\nIssue 21's targets")
    for label, good in checks:
        print(f"  [{'ok' if good else 'MISSED'}] {label}")


if __name__ == "__main__":
    main()
