"""The torch model adapter, with small local models of LocoTrack's and CoTracker's signatures."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from tt_viz.io.landmarks import Annotation, Landmark  # noqa: E402
from tt_viz.tracking import (  # noqa: E402
    PointTracker,
    TorchPointTracker,
    TrackResult,
    track_landmarks,
)
from tt_viz.tracking.learned import load_torch_model  # noqa: E402

T = 30
W, H = 96, 64
DARK = {4, 11, 12, 25}  # frames the models call occluded (they look at the video)
V_MODEL = (1.5, -0.75)  # px per frame in the model's coordinates, (x, y)


class LocoShift(torch.nn.Module):
    """LocoTrack's signature: every query moves at a known velocity; a dark frame occludes.

    It checks the conventions it is given: video (B, T, H, W, 3) in [-1, 1], H and W multiples of
    8, queries (B, N, 3) as (t, y, x).
    """

    def __init__(self) -> None:
        super().__init__()
        self.register_buffer("velocity", torch.tensor(V_MODEL))

    def forward(self, video: torch.Tensor, queries: torch.Tensor) -> dict[str, torch.Tensor]:
        b, t, h, w, c = video.shape
        assert c == 3 and h % 8 == 0 and w % 8 == 0
        assert float(video.min()) >= -1.0 and float(video.max()) <= 1.0
        n = queries.shape[1]
        frame = torch.arange(t, dtype=torch.float32)
        dt = frame[None, None, :] - queries[..., 0:1]  # (B, N, T)
        x = queries[..., 2:3] + self.velocity[0] * dt
        y = queries[..., 1:2] + self.velocity[1] * dt
        dark = video.mean(dim=(2, 3, 4)) < -0.5  # (B, T)
        occ = torch.where(dark, 10.0, -10.0)[:, None, :].expand(b, n, t)
        return {
            "tracks": torch.stack([x, y], dim=-1),
            "occlusion": occ,
            "expected_dist": torch.full((b, n, t), -10.0),
        }


class CoShift(torch.nn.Module):
    """CoTracker's signature: video (B, T, 3, H, W) in 0..255, queries (B, N, 3) as (t, x, y)."""

    def forward(self, video: torch.Tensor, queries: torch.Tensor | None = None):
        assert queries is not None
        b, t, c = video.shape[:3]
        assert c == 3 and float(video.max()) > 1.5  # 0..255, not [-1, 1]
        n = queries.shape[1]
        frame = torch.arange(t, dtype=torch.float32)
        dt = frame[None, :, None] - queries[:, None, :, 0]  # (B, T, N)
        x = queries[:, None, :, 1] + V_MODEL[0] * dt
        y = queries[:, None, :, 2] + V_MODEL[1] * dt
        bright = video.mean(dim=(2, 3, 4)) > 50.0  # (B, T)
        vis = torch.where(bright, 0.9, 0.1)[:, :, None].expand(b, t, n)
        return torch.stack([x, y], dim=-1), vis


class Brightest(torch.nn.Module):
    """Finds the brightest pixel of each frame, in its convention's coordinates (LocoTrack: pixel
    centres at +0.5; CoTracker: at integers)."""

    def __init__(self, convention: str) -> None:
        super().__init__()
        self.cotracker = convention == "cotracker"

    def forward(self, video: torch.Tensor, queries: torch.Tensor | None = None):
        assert queries is not None
        if self.cotracker:
            v = video.mean(dim=2)  # (B, T, H, W)
        else:
            v = video.mean(dim=-1)
        b, t, h, w = v.shape
        flat = v.reshape(b, t, h * w).argmax(dim=-1)
        row = torch.div(flat, w, rounding_mode="floor").float()
        col = (flat % w).float()
        off = 0.0 if self.cotracker else 0.5
        n = queries.shape[1]
        xy = torch.stack([col + off, row + off], dim=-1)  # (B, T, 2)
        if self.cotracker:
            return xy[:, :, None, :].expand(b, t, n, 2), torch.ones(b, t, n, dtype=torch.bool)
        return {"tracks": xy[:, None].expand(b, n, t, 2), "occlusion": torch.full((b, n, t), -9.0)}


def _video(seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    frames = []
    for k in range(T):
        f = rng.integers(60, 255, (H, W, 3), dtype=np.uint8)
        if k in DARK:
            f = (f // 16).astype(np.uint8)
        frames.append(f)
    return frames


QUERIES = np.array([[10.0, 20.0], [50.5, 33.25], [80.0, 12.0]])


def _expected(query_frame: int, scale: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    dt = np.arange(T)[:, None, None] - query_frame
    v = np.array(V_MODEL) / np.array(scale)  # our pixels per frame
    xy = QUERIES[None] + dt * v[None, None]
    visible = np.array([k not in DARK for k in range(T)])[:, None].repeat(len(QUERIES), axis=1)
    return xy, visible


@pytest.mark.parametrize("convention", ["locotrack", "cotracker"])
@pytest.mark.parametrize("resize", [None, (48, 32)])
def test_conventions_and_resize_scaling(convention, resize):
    model = LocoShift() if convention == "locotrack" else CoShift()
    frames = _video()
    tracker = TorchPointTracker(model, convention=convention, window=None, resize=resize)
    q = 7
    res = tracker.track(lambda: iter(frames), T, QUERIES, q)
    scale = (1.0, 1.0) if resize is None else (resize[0] / W, resize[1] / H)
    xy, visible = _expected(q, scale)
    np.testing.assert_allclose(res.xy, xy, atol=1e-4)
    np.testing.assert_array_equal(res.visible, visible)
    assert res.confidence is not None and res.confidence.shape == (T, len(QUERIES))


@pytest.mark.parametrize("convention", ["locotrack", "cotracker"])
@pytest.mark.parametrize("query_frame", [0, 17, T - 1])
def test_windows_give_the_one_window_result(convention, query_frame):
    model = LocoShift() if convention == "locotrack" else CoShift()
    frames = _video(1)
    seen: list[int] = []
    one = TorchPointTracker(model, convention=convention, window=None, resize=(48, 32))
    many = TorchPointTracker(model, convention=convention, window=8, overlap=3, resize=(48, 32))
    a = one.track(lambda: iter(frames), T, QUERIES, query_frame)
    b = many.track(lambda: iter(frames), T, QUERIES, query_frame, progress=seen.append)
    np.testing.assert_allclose(b.xy, a.xy, atol=1e-3)
    np.testing.assert_array_equal(b.visible, a.visible)
    assert seen[-1] == T
    assert len(many._windows(T)) > 3


def test_pixel_convention_half_pixel():
    # One bright pixel at (row r, column c): its centre is (c + 0.5, r + 0.5) in our pixels.
    h, w = 60, 100  # not multiples of 8: LocoTrack input gets padded, coordinates unchanged
    rows, cols = [5, 17, 40], [3, 50, 91]
    frames = []
    for r, c in zip(rows, cols, strict=True):
        f = np.zeros((h, w, 3), np.uint8)
        f[r, c] = 255
        frames.append(f)
    for convention in ("locotrack", "cotracker"):
        tracker = TorchPointTracker(Brightest(convention), convention=convention, resize=None)
        res = tracker.track(lambda: iter(frames), 3, np.array([[1.0, 1.0]]), 0)
        np.testing.assert_allclose(res.xy[:, 0], np.c_[cols, rows] + 0.5)
        assert res.visible.all()
    # Resized by 2: a 2x2 bright block becomes one pixel; back in our pixels, the block's centre.
    big = []
    for r, c in zip(rows, cols, strict=True):
        f = np.zeros((128, 256, 3), np.uint8)
        f[2 * r : 2 * r + 2, 2 * c : 2 * c + 2] = 255
        big.append(f)
    for convention in ("locotrack", "cotracker"):
        tracker = TorchPointTracker(Brightest(convention), convention=convention, resize=(128, 64))
        res = tracker.track(lambda: iter(big), 3, np.array([[1.0, 1.0]]), 0)
        np.testing.assert_allclose(res.xy[:, 0], 2 * np.c_[cols, rows] + 1.0)


def test_visibility_threshold_combines_occlusion_and_distance():
    class Logits(torch.nn.Module):
        def forward(self, video, queries):
            n, t = queries.shape[1], video.shape[1]
            occ = torch.tensor([-2.0, -1.0, 0.0, 3.0])[:t]
            dist = torch.tensor([-2.0, -0.5, -20.0, -20.0])[:t]
            return {
                "tracks": torch.zeros(1, n, t, 2),
                "occlusion": occ.expand(1, n, t),
                "expected_dist": dist.expand(1, n, t),
            }

    frames = [np.zeros((16, 16, 3), np.uint8)] * 4
    tracker = TorchPointTracker(Logits(), resize=None, window=None)
    res = tracker.track(lambda: iter(frames), 4, np.array([[1.0, 1.0]]), 0)
    # 0.88 * 0.88 = 0.78 > 0.5; 0.73 * 0.62 = 0.45; 0.5 * 1.0 = 0.5 (not above); 0.05
    np.testing.assert_array_equal(res.visible[:, 0], [True, False, False, False])
    np.testing.assert_allclose(res.confidence[0, 0], (1 - 1 / (1 + np.exp(2))) ** 2, rtol=1e-5)


@pytest.mark.slow
def test_checkpoints_load_locally(tmp_path):
    frames = _video()
    ref = TorchPointTracker(LocoShift(), window=None).track(lambda: iter(frames), T, QUERIES, 0)
    # A state dict, with the factory that builds the empty model.
    sd = tmp_path / "locoshift.pt"
    torch.save({"state_dict": LocoShift().state_dict()}, sd)
    a = TorchPointTracker(sd, model_factory=LocoShift, window=None)
    np.testing.assert_allclose(a.track(lambda: iter(frames), T, QUERIES, 0).xy, ref.xy)

    # A torch.export program, with dynamic frame and query counts.
    class Plain(LocoShift):
        def forward(self, video, queries):  # no data-dependent checks: exportable
            b, t = video.shape[:2]
            n = queries.shape[1]
            dt = torch.arange(t, dtype=torch.float32)[None, None, :] - queries[..., 0:1]
            x = queries[..., 2:3] + self.velocity[0] * dt
            y = queries[..., 1:2] + self.velocity[1] * dt
            dark = video.mean(dim=(2, 3, 4)) < -0.5
            occ = torch.where(dark, 10.0, -10.0)[:, None, :].expand(b, n, t)
            return {"tracks": torch.stack([x, y], dim=-1), "occlusion": occ}

    dims = (
        {1: torch.export.Dim("T", min=2, max=4096)},
        {1: torch.export.Dim("N", min=1, max=4096)},
    )
    example = (torch.zeros(1, 8, 256, 256, 3), torch.zeros(1, 3, 3))  # the default resize
    pt2 = tmp_path / "locoshift.pt2"
    torch.export.save(torch.export.export(Plain(), example, dynamic_shapes=dims), str(pt2))
    e = TorchPointTracker(pt2, window=12, overlap=4)
    np.testing.assert_allclose(e.track(lambda: iter(frames), T, QUERIES, 0).xy, ref.xy, atol=1e-4)
    # TorchScript (deprecated by torch, still read).
    ts = tmp_path / "locoshift.ts"
    with pytest.warns(DeprecationWarning):
        torch.jit.save(torch.jit.script(LocoShift()), str(ts))
    b = TorchPointTracker(ts, window=None)
    np.testing.assert_allclose(b.track(lambda: iter(frames), T, QUERIES, 0).xy, ref.xy)
    # A whole pickled module only when allowed.
    pk = tmp_path / "whole.pt"
    torch.save(LocoShift(), pk)
    with pytest.raises(ValueError, match="allow_pickle"):
        TorchPointTracker(pk)
    c = TorchPointTracker(pk, allow_pickle=True, window=None)
    np.testing.assert_allclose(c.track(lambda: iter(frames), T, QUERIES, 0).xy, ref.xy)
    # A state dict that does not fit the model.
    bad = tmp_path / "bad.pt"
    torch.save({"other": torch.zeros(3)}, bad)
    with pytest.raises(ValueError, match="does not fit"):
        load_torch_model(bad, model_factory=LocoShift)


def test_missing_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="never downloads"):
        TorchPointTracker(tmp_path / "locotrack_base.ckpt")


def test_bad_settings():
    with pytest.raises(ValueError, match="convention"):
        TorchPointTracker(LocoShift(), convention="tapnext")
    with pytest.raises(ValueError, match="multiples of 8"):
        TorchPointTracker(LocoShift(), resize=(250, 250))
    with pytest.raises(ValueError, match="overlap"):
        TorchPointTracker(LocoShift(), window=8, overlap=8)
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="CUDA"):
            TorchPointTracker(LocoShift(), device="cuda")


def test_adapter_plugs_into_track_landmarks():
    frames = _video()
    ann = Annotation(
        frame=0,
        landmarks=(
            Landmark("t0", "tissue", (10.0, 20.0), "r"),
            Landmark("t1", "tissue", (50.5, 33.25), "r"),
            Landmark("tip", "tool_tip", (80.0, 12.0)),
            Landmark("s0", "tool_shaft", (70.0, 12.0)),
        ),
    )
    tracker: PointTracker = TorchPointTracker(LocoShift(), window=12, overlap=4, resize=(48, 32))
    tracks = track_landmarks(ann, lambda: iter(frames), T, tracker=tracker)
    np.testing.assert_array_equal(tracks.ids, ["t0", "t1", "tip", "s0"])
    xy, _ = _expected(0, (0.5, 0.5))
    np.testing.assert_allclose(tracks.xy[:, :3], xy, atol=1e-3)
    # The whole PointTracker signature: masks and groups are accepted (and ignored).
    no_tool = [np.zeros(f.shape[:2], bool) for f in frames]
    res = tracker.track(
        lambda: iter(frames), T, ann.xy, 0, lambda: iter(no_tool), None, groups=np.r_[0, 0, 1, 1]
    )
    assert isinstance(res, TrackResult)
    assert res.xy.shape == (T, 4, 2) and res.xy.dtype == np.float64
    assert res.visible.shape == (T, 4) and res.visible.dtype == np.bool_
    assert res.confidence is not None and res.confidence.shape == (T, 4)
    assert ((res.confidence >= 0) & (res.confidence <= 1)).all()
    np.testing.assert_array_equal(res.xy, tracks.xy)
    np.testing.assert_array_equal(res.visible, tracks.visible)
