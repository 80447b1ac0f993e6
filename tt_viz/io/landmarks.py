"""``landmarks.json``: the expert annotation of one frame (format version 1, docs/formats.md)."""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from tt_viz.io.errors import InputError

__all__ = [
    "FORMAT_VERSION",
    "ROLES",
    "Annotation",
    "Landmark",
    "parse_annotation",
    "read_landmarks",
    "write_landmarks",
]


FORMAT_VERSION = 1
ROLES = ("tissue", "tool_tip", "tool_shaft")


@dataclass(frozen=True)
class Landmark:
    """One annotated point: ``xy`` in pixels (x right, y down)."""

    id: str
    role: str
    xy: tuple[float, float]
    cluster: str | None = None


@dataclass(frozen=True)
class Annotation:
    """The landmarks annotated on frame ``frame`` of a session."""

    frame: int
    landmarks: tuple[Landmark, ...]

    @property
    def ids(self) -> NDArray[np.str_]:
        """Landmark ids, shape (N,)."""
        return np.array([lm.id for lm in self.landmarks], dtype=str)

    @property
    def xy(self) -> NDArray[np.float64]:
        """Annotated positions, shape (N, 2), pixels."""
        return np.array([lm.xy for lm in self.landmarks], dtype=np.float64).reshape(-1, 2)

    @property
    def roles(self) -> NDArray[np.str_]:
        """Roles, shape (N,)."""
        return np.array([lm.role for lm in self.landmarks], dtype=str)

    def indices(self, role: str) -> NDArray[np.intp]:
        """Indices of the landmarks with ``role``."""
        return np.flatnonzero(self.roles == role)

    @property
    def clusters(self) -> list[str | None]:
        """Expert cluster name of each landmark (None for tools and unlabelled tissue)."""
        return [lm.cluster for lm in self.landmarks]

    def validate(
        self,
        image_size: tuple[int, int] | None = None,
        source: str = "landmarks",
        *,
        require_tool: bool = True,
    ) -> None:
        """Check roles, ids, cluster sizes and (optionally) that points lie inside ``(W, H)``;
        ``require_tool`` False allows an annotation without tool landmarks (tissue only)."""
        _validate(self, image_size, source, require_tool)


def _fail(source: str, message: str) -> InputError:
    return InputError(f"{source}: {message}")


def _parse_landmark(item: object, index: int, source: str) -> Landmark:
    if not isinstance(item, dict):
        raise _fail(source, f"landmark #{index} is not an object")
    lid = item.get("id")
    if not isinstance(lid, str) or not lid:
        raise _fail(source, f"landmark #{index} has no string 'id'")
    role = item.get("role")
    if role not in ROLES:
        raise _fail(source, f"landmark {lid!r} has role {role!r}; expected one of {list(ROLES)}")
    xy = item.get("xy")
    if (
        not isinstance(xy, list | tuple)
        or len(xy) != 2
        or not all(isinstance(v, int | float) and not isinstance(v, bool) for v in xy)
        or not all(math.isfinite(v) for v in xy)
    ):
        raise _fail(source, f"landmark {lid!r} needs 'xy' as two finite numbers, got {xy!r}")
    cluster = item.get("cluster")
    if cluster is not None and (not isinstance(cluster, str) or not cluster):
        raise _fail(source, f"landmark {lid!r} has a 'cluster' that is not a non-empty string")
    if cluster is not None and role != "tissue":
        raise _fail(source, f"landmark {lid!r} has a 'cluster' but role {role!r}; only tissue has")
    return Landmark(id=lid, role=role, xy=(float(xy[0]), float(xy[1])), cluster=cluster)


def _validate(
    ann: Annotation, image_size: tuple[int, int] | None, source: str, require_tool: bool = True
) -> None:
    ids = [lm.id for lm in ann.landmarks]
    seen: set[str] = set()
    for lid in ids:
        if lid in seen:
            raise _fail(source, f"landmark id {lid!r} appears twice")
        seen.add(lid)
    roles = [lm.role for lm in ann.landmarks]
    n_tip = roles.count("tool_tip")
    tissue_only = not require_tool and n_tip == 0 and "tool_shaft" not in roles
    if n_tip != 1 and not tissue_only:
        raise _fail(source, f"needs exactly one 'tool_tip' landmark, found {n_tip}")
    if roles.count("tool_shaft") < 1 and not tissue_only:
        raise _fail(source, "needs at least one 'tool_shaft' landmark, found none")
    if roles.count("tissue") < 1:
        raise _fail(source, "needs tissue landmarks, found none")
    counts: dict[str, int] = {}
    for lm in ann.landmarks:
        if lm.cluster is not None:
            counts[lm.cluster] = counts.get(lm.cluster, 0) + 1
    for name, n in sorted(counts.items()):
        if n < 2:
            raise _fail(source, f"cluster {name!r} has {n} landmark; each cluster needs at least 2")
    if image_size is not None:
        w, h = image_size
        for lm in ann.landmarks:
            x, y = lm.xy
            if not (0.0 <= x < w and 0.0 <= y < h):
                raise _fail(
                    source, f"landmark {lm.id!r} at ({x:g}, {y:g}) lies outside the {w}x{h} image"
                )


def read_landmarks(
    path: str | Path, image_size: tuple[int, int] | None = None, *, require_tool: bool = True
) -> Annotation:
    """Read and validate ``landmarks.json``.

    Parameters
    ----------
    path : path of the file.
    image_size : optional ``(width, height)``; landmarks outside it are an error.
    require_tool : False accepts an annotation with no tool landmarks at all (tissue only).

    Raises
    ------
    InputError
        With a message naming the file, the landmark and the problem.
    """
    path = Path(path)
    source = str(path)
    try:
        raw = json.loads(path.read_text())
    except FileNotFoundError:
        raise _fail(source, "file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise _fail(source, f"not valid JSON ({err})") from None
    return parse_annotation(raw, source, image_size, require_tool=require_tool)


def parse_annotation(
    raw: object,
    source: str,
    image_size: tuple[int, int] | None = None,
    *,
    check: bool = True,
    require_tool: bool = True,
) -> Annotation:
    """An :class:`Annotation` from a decoded ``landmarks.json`` document.

    What :func:`read_landmarks` runs after decoding the file (so ``tt-viz annotate`` gives the
    same errors). ``check=False`` reads the landmarks without the rules on the set (one tool tip,
    cluster sizes, inside ``(W, H)``): an annotation still being made; ``require_tool`` as in
    :func:`read_landmarks`.
    """
    if not isinstance(raw, dict):
        raise _fail(source, "top level must be an object")
    version = raw.get("version")
    if version != FORMAT_VERSION:
        raise _fail(source, f"unsupported version {version!r}; expected {FORMAT_VERSION}")
    frame = raw.get("frame", 0)
    if not isinstance(frame, int) or isinstance(frame, bool) or frame < 0:
        raise _fail(source, f"'frame' must be a non-negative integer, got {frame!r}")
    items = raw.get("landmarks")
    if not isinstance(items, list) or (check and not items):
        raise _fail(source, "'landmarks' must be a non-empty list")
    ann = Annotation(
        frame=frame,
        landmarks=tuple(_parse_landmark(item, i, source) for i, item in enumerate(items)),
    )
    if check:
        _validate(ann, image_size, source, require_tool)
    return ann


def write_landmarks(path: str | Path, annotation: Annotation) -> None:
    """Write ``annotation`` as ``landmarks.json`` (version 1)."""
    items = []
    for lm in annotation.landmarks:
        item: dict[str, object] = {"id": lm.id, "role": lm.role}
        if lm.cluster is not None:
            item["cluster"] = lm.cluster
        item["xy"] = [float(lm.xy[0]), float(lm.xy[1])]
        items.append(item)
    doc = {"version": FORMAT_VERSION, "frame": int(annotation.frame), "landmarks": items}
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")
