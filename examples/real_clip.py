"""The real in-vivo clip in the visual debugger: tracked tissue, its regions and reference frame.

    python examples/real_clip.py [--out recordings/real_clip.rrd] [--clusters 3] [--clip FILE]

The clip (shipped in ``tt_viz/data/``: 10 frames of in-vivo tissue, side-by-side stereo, from
the SurgT labelling tool's sample data, Apache-2.0; see ``tt_viz/data/README.md``) has no tool
in view, so there is no tool pose to model; what it shows is the tissue half of the pipeline on
real texture, specular highlights and real video decoding. A grid of points is laid on the left
eye's first frame as unlabelled tissue landmarks, grouped into regions by KMeans, tracked by the
default Lucas-Kanade tracker; the recording holds the video, the tracks, the region Gaussians and
the PCA reference frame frame by frame. Open it with ``tt-viz replay``.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from tt_viz import SessionInput, Settings, track_landmarks
from tt_viz.io.frames import VideoFile
from tt_viz.io.landmarks import Annotation, Landmark
from tt_viz.pipeline import tissue_stage
from tt_viz.synthetic import REAL_CLIP
from tt_viz.viz import open_recording


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--clip", type=Path, default=REAL_CLIP)
    ap.add_argument("--out", type=Path, default=Path("recordings/real_clip.rrd"))
    ap.add_argument("--clusters", type=int, default=3)
    args = ap.parse_args()
    if not args.clip.is_file():
        raise SystemExit(f"{args.clip}: not found (the clip ships in tt_viz/data/)")
    video = VideoFile.open(args.clip)
    w, h = video.size[0] // 2, video.size[1]

    def left_eye():  # the left half of each side-by-side stereo frame
        return (frame[:, :w].copy() for frame in video)

    gx, gy = np.meshgrid(np.linspace(0.2 * w, 0.8 * w, 9), np.linspace(0.25 * h, 0.75 * h, 5))
    points = np.column_stack([gx.ravel(), gy.ravel()])
    # Tissue landmarks without an expert cluster: the regions come from KMeans (--clusters).
    annotation = Annotation(
        frame=0,
        landmarks=tuple(
            Landmark(id=f"tissue_{i:02d}", role="tissue", xy=(float(x), float(y)))
            for i, (x, y) in enumerate(points)
        ),
    )
    tracks = track_landmarks(annotation, left_eye, video.n_frames)
    regions, gaussians, frames = tissue_stage(
        annotation, tracks, Settings(n_clusters=args.clusters)
    )
    session = SessionInput(
        name="surgt_in_vivo",
        annotation=annotation,
        tracks=tracks,
        image_size=(w, h),
        iter_frames=left_eye,
        fps=video.fps,
        n_frames=video.n_frames,
    )
    observer = open_recording(save=args.out, sessions=[session.name])
    try:
        observer.session_started(session)
        observer.tracks_ready(session, tracks)
        observer.tissue_ready(session, tracks, regions, gaussians, frames)
    finally:
        observer.close()
    turn = np.degrees(np.ptp(np.unwrap(frames.angle)))
    drift = np.linalg.norm(frames.origin[-1] - frames.origin[0])
    print(
        f"{video.n_frames} frames, {len(points)} points in {regions.n_regions} regions; "
        f"visible {100 * tracks.visible.mean():.0f}% of point-frames; reference frame moved "
        f"{drift:.1f} px and turned {turn:.2f}°"
    )
    print(f"recording: {args.out}  (tt-viz replay {args.out})")


if __name__ == "__main__":
    main()
