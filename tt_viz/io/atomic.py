"""Write files so that a reader never sees a partial one: a temporary name, then a rename; and a
run's whole output folder the same way (:class:`RunFolder`)."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

__all__ = [
    "RunFolder",
    "atomic_copy",
    "atomic_destination",
    "atomic_write_text",
]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


@contextmanager
def atomic_destination(path: str | Path, suffix: str = ".part") -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path``.

    The file gets the permissions a plain ``open(path, "w")`` would give it. On any error the
    temporary file is removed and ``path`` is left as it was.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix, dir=path.parent)
    os.close(fd)
    try:
        yield Path(tmp)
        os.chmod(tmp, 0o666 & ~_umask())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically."""
    with atomic_destination(path) as tmp:
        tmp.write_text(text, newline="")


def atomic_copy(src: str | Path, dest: str | Path) -> None:
    """Copy ``src`` to ``dest`` atomically."""
    with atomic_destination(dest) as tmp:
        shutil.copyfile(src, tmp)


class RunFolder:
    """Collects a run's files in a hidden temporary folder inside ``out`` and moves them into
    ``out`` at :meth:`commit`; :meth:`discard` removes them (and ``out`` itself when the run
    created it), so a failed run leaves the folder as it was."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.created = not out.exists()
        out.mkdir(parents=True, exist_ok=True)
        self.tmp = Path(tempfile.mkdtemp(prefix=".tt-viz-run.", dir=out))

    def commit(self) -> None:
        # tracks/ holds exactly this run's sessions: drop those an earlier run left there.
        if (self.tmp / "tracks").is_dir() and (self.out / "tracks").is_dir():
            for stale in (self.out / "tracks").rglob("*.npz"):
                if not (self.tmp / stale.relative_to(self.out)).exists():
                    stale.unlink()
        for item in sorted(self.tmp.rglob("*")):
            if item.is_file():
                dest = self.out / item.relative_to(self.tmp)
                dest.parent.mkdir(parents=True, exist_ok=True)
                item.replace(dest)
        shutil.rmtree(self.tmp, ignore_errors=True)

    def discard(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)
        if self.created:
            shutil.rmtree(self.out, ignore_errors=True)
