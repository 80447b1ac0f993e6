"""Keys of a batch's inputs: content hashes that say whether a session's stored outputs are
current. A session's *input key* covers the bytes of every file its preparation reads (frames,
masks, ``landmarks.json``, ``tracks.npz`` with ``--use-tracks``) and the options it depends on;
the *model key* covers the training sessions' input keys and the model options; a session's
*output key* combines its input key, the model key and the prediction options."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Sequence
from pathlib import Path

from tt_viz import __version__
from tt_viz.io.depth import POSES_FILE
from tt_viz.io.session import Session

__all__ = [
    "CACHE_LAYOUT",
    "CHUNK",
    "combine",
    "file_digest",
    "input_key",
    "model_key",
    "output_key",
    "session_files",
]


CHUNK = 1 << 20
CACHE_LAYOUT = 2
"""The layout of the classes a batch pickles (``prepared.pkl``, ``result.pkl``), in every key: 2
since the modules moved into ``tt_viz.tissue``, ``tt_viz.learn`` and ``tt_viz.commands``, so that
a batch never takes the outputs of one that pickled them elsewhere for current."""


def file_digest(path: Path) -> str:
    """SHA-256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(CHUNK):
            h.update(chunk)
    return h.hexdigest()


def combine(*parts: object) -> str:
    """SHA-256 of the JSON of ``parts`` (strings, numbers, lists, dicts), with the package
    version and :data:`CACHE_LAYOUT`, so that a new tt-viz never takes an old one's outputs for
    current."""
    text = json.dumps(["tt-viz", __version__, CACHE_LAYOUT, *parts], sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def session_files(session: Session, use_tracks: bool) -> list[Path]:
    """The files a session's preparation reads, in a fixed order."""
    frames = getattr(session.frames, "source", session.frames)  # the frames under a crop
    files = list(getattr(frames, "paths", None) or [frames.path])  # image folder or video
    files += list(session.mask_paths or ())
    files.append(session.path / "landmarks.json")
    if session.has_depth:  # the 3D stage's inputs
        files += [*(session.depth_paths or ()), session.path / POSES_FILE]
    if use_tracks and session.tracks_path is not None:
        files.append(session.tracks_path)
    return files


def input_key(
    name: str, held_out: bool, files: Iterable[Path], fingerprint: dict[str, object]
) -> str:
    """The input key: each file's name and content digest, the session's role and options."""
    digests = [[Path(f).name, file_digest(Path(f))] for f in files]
    return combine("input", name, held_out, digests, fingerprint)


def model_key(training: Sequence[tuple[str, str]], fingerprint: dict[str, object]) -> str:
    """The model key of the training sessions' ``(name, input key)`` in order, and the options."""
    return combine("model", [list(t) for t in training], fingerprint)


def output_key(inputs: str, model: str, horizons: Sequence[int]) -> str:
    """A session's output key: its input key, the model's, the online horizons."""
    return combine("output", inputs, model, sorted(horizons))
