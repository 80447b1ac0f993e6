"""The package's structure: who may import rerun and click, no import cycles, packages in layers,
few modules at the top, short files, ``__all__`` in every module, and a layout in
docs/architecture.md that names every module.

Imports are read with :mod:`ast` (every ``import``/``from ... import`` statement anywhere in a
file, inside functions and ``if TYPE_CHECKING:`` blocks too, and ``importlib.import_module`` /
``__import__`` calls with a constant name), never with a text search.

The rules, as checked:

1. ``rerun`` and ``rerun.*`` are imported only by modules under ``tt_viz/viz/``.
2. ``click`` (and ``click.*``) is imported only by the command-line package ``tt_viz/cli/``.
3. The graph of imports between ``tt_viz`` modules has no cycle. An edge goes from the importing
   module to the most specific module the statement names: ``from tt_viz.a import b`` points to
   ``tt_viz.a.b`` when that is a module, otherwise to ``tt_viz.a`` (its ``__init__.py``);
   relative imports are resolved against the importing module's package. The implicit import of
   parent packages is not an edge.
4. No Python module under ``tt_viz/`` is over 600 lines, no other text file (``__pycache__``
   aside) over 700.
5. docs/architecture.md's ``## Layout`` section (up to the next heading) names every module. An
   *entry* is a line whose first word starts with ``tt_viz/``, together with the lines below it
   that do not. Every ``tt_viz/...`` path in the section must exist (a trailing ``/`` asks for a
   folder). Every folder of ``tt_viz/`` holding a ``.py`` file must be named with its trailing
   ``/``, and every ``.py`` file other than ``__init__.py`` must be named by its path anywhere in
   the section or by its file name (``lk.py``) in the entry of its own folder
   (``tt_viz/tracking/``).
6. At most six modules lie at ``tt_viz/``'s top; the rest is in packages named for what they hold.
7. The packages (and the top's modules) stand in layers, :data:`LAYERS`, lowest first: a module
   imports from its own unit and from units of lower layers only, never from one beside it or
   above it (``tt_viz.__version__`` aside). A unit is a top-level package or module of
   ``tt_viz``; the API at ``tt_viz/__init__.py`` is the top.
8. Every module declares ``__all__``; a module's (other than a package's ``__init__.py``, which
   re-exports) names only what it defines itself, so that each name has one home
   (``tt_viz/model/_validation.py``, scikit-learn's helpers behind one module, aside).
"""

from __future__ import annotations

import ast
import functools
import re
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGE = REPO / "tt_viz"
MAX_LINES = 600
"""Most lines of a Python module."""
MAX_TEXT_LINES = 700
"""Most lines of any other text file (the annotation page's script, styles, notes)."""
MAX_TOP_MODULES = 6
LAYERS: tuple[tuple[str, ...], ...] = (
    ("geometry",),
    ("io",),
    ("model", "tissue", "tracking"),
    ("learn",),
    ("records",),
    ("metrics", "synthetic"),
    ("pipeline",),
    ("report",),
    ("annotate", "viz"),
    ("batch",),
    ("commands",),
    ("cli",),
    ("__main__", ""),
)
"""The units of ``tt_viz`` by layer, lowest first (``""``: the API, ``tt_viz/__init__.py``)."""
REEXPORTING = {"tt_viz/model/_validation.py"}
"""Modules whose ``__all__`` names what they import: their purpose is to stand in for another."""


# ---------------------------------------------------------------------------- reading imports


@dataclass(frozen=True)
class Import:
    """One imported name, resolved to absolute dotted form.

    ``module`` is what the statement imports from (``a.b`` for ``import a.b`` and for
    ``from a.b import c``); ``name`` is the imported name for a from-import (``c``), else ``None``.
    """

    line: int
    module: str
    name: str | None = None


def module_name(path: Path, root: Path) -> str:
    """Dotted module name of ``path`` inside the package folder ``root`` (``root.name`` first)."""
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(module: str | None, level: int, importer: str, is_package: bool) -> str:
    if level == 0:
        return module or ""
    package = importer.split(".") if is_package else importer.split(".")[:-1]
    base = package[: len(package) - (level - 1)]
    return ".".join([*base, module] if module else base)


def read_imports(path: Path, root: Path) -> list[Import]:
    """Every import in the file at ``path`` (a module of the package folder ``root``)."""
    text = path.read_text(encoding="utf-8")
    return list(_imports(text, module_name(path, root), path.name == "__init__.py"))


@functools.cache
def _imports(text: str, importer: str, is_package: bool) -> tuple[Import, ...]:
    out: list[Import] = []
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, ast.Import):
            out += [Import(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node.module, node.level, importer, is_package)
            out += [Import(node.lineno, base, alias.name) for alias in node.names]
        elif (
            isinstance(node, ast.Call)
            and _call_name(node.func) in {"import_module", "importlib.import_module", "__import__"}
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.append(Import(node.lineno, node.args[0].value))
    return tuple(out)


def _call_name(func: ast.expr) -> str:
    if isinstance(func, ast.Name):
        return func.id
    if isinstance(func, ast.Attribute) and isinstance(func.value, ast.Name):
        return f"{func.value.id}.{func.attr}"
    return ""


def python_files(root: Path) -> Iterator[Path]:
    """The ``.py`` files under ``root``, sorted, ``__pycache__`` left out."""
    return (p for p in sorted(root.rglob("*.py")) if "__pycache__" not in p.parts)


def _rel(path: Path, root: Path) -> str:
    return path.relative_to(root.parent).as_posix()


# ---------------------------------------------------------------------------- the checkers


def foreign_imports(root: Path, top: str, allowed: Callable[[str], bool]) -> list[str]:
    """``"path:line imports X"`` for each import of ``top`` / ``top.*`` from a file not allowed.

    ``allowed`` takes the file's path relative to ``root.parent`` (``tt_viz/viz/recorder.py``).
    """
    found = []
    for path in python_files(root):
        rel = _rel(path, root)
        if allowed(rel):
            continue
        for imp in read_imports(path, root):
            if imp.module == top or imp.module.startswith(top + "."):
                found.append(f"{rel}:{imp.line} imports {imp.module}")
    return found


def import_graph(root: Path) -> dict[str, set[str]]:
    """Module -> the package modules it imports (rule 3's edges), for the package at ``root``."""
    files = {module_name(p, root): p for p in python_files(root)}

    def target(dotted: str) -> str | None:
        parts = dotted.split(".")
        for k in range(len(parts), 0, -1):
            candidate = ".".join(parts[:k])
            if candidate in files:
                return candidate
        return None

    graph: dict[str, set[str]] = {name: set() for name in files}
    for name, path in files.items():
        for imp in read_imports(path, root):
            dotted = f"{imp.module}.{imp.name}" if imp.name else imp.module
            to = target(dotted) if dotted else None
            if to is not None and to != name:
                graph[name].add(to)
    return graph


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One shortest cycle (``[a, b, ..., a]``) per strongly connected group of modules."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    groups: list[set[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm; the graphs here are small
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.add(w)
                if w == v:
                    break
            if len(group) > 1:
                groups.append(group)

    for v in sorted(graph):
        if v not in index:
            visit(v)

    cycles = []
    for group in groups:
        start = min(group)
        parent: dict[str, str] = {}
        frontier = [start]
        while frontier and start not in parent:  # breadth first, back to start
            nxt = []
            for v in frontier:
                for w in sorted(graph[v] & group):
                    if w not in parent:
                        parent[w] = v
                        nxt.append(w)
            frontier = nxt
        cycle = [start]
        v = parent[start]
        while v != start:
            cycle.append(v)
            v = parent[v]
        cycles.append([start, *reversed(cycle[1:]), start])
    return sorted(cycles)


def long_files(root: Path, limit: int = MAX_LINES, text_limit: int = MAX_TEXT_LINES) -> list[str]:
    """``"path: N lines"`` for each Python module under ``root`` over ``limit`` lines and each
    other text file over ``text_limit``."""
    found = []
    for path in sorted(root.rglob("*")):
        if not path.is_file() or "__pycache__" in path.parts:
            continue
        try:
            n = len(path.read_text(encoding="utf-8").splitlines())
        except UnicodeDecodeError:  # binary data (the bundled image)
            continue
        if n > (limit if path.suffix == ".py" else text_limit):
            found.append(f"{_rel(path, root)}: {n} lines")
    return found


def top_modules(root: Path) -> list[str]:
    """The ``.py`` files directly in the package folder ``root``, by name."""
    return sorted(p.name for p in root.glob("*.py"))


def unit_of(module: str) -> str:
    """The unit of a dotted module name: ``tt_viz.learn.selection`` -> ``learn``,
    ``tt_viz.pipeline`` -> ``pipeline``, ``tt_viz`` -> ``""`` (the package itself)."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def layer_violations(root: Path, layers: tuple[tuple[str, ...], ...] = LAYERS) -> list[str]:
    """``"path:line imports X (unit a, layer i) from unit b (layer j)"`` for each import of a
    ``tt_viz`` module of a unit not below the importer's, and ``"unit u has no layer"`` for each
    unit :data:`LAYERS` does not place (rule 7)."""
    layer = {u: i for i, units in enumerate(layers) for u in units}
    top = root.name
    found = []
    units = {unit_of(module_name(p, root)) for p in python_files(root)}
    found += [f"unit {u or top!r} has no layer" for u in sorted(units - set(layer))]
    for path in python_files(root):
        me = unit_of(module_name(path, root))
        for imp in read_imports(path, root):
            if imp.module != top and not imp.module.startswith(top + "."):
                continue
            if imp.module == top and imp.name == "__version__":
                continue
            dotted = f"{imp.module}.{imp.name}" if imp.name else imp.module
            it = unit_of(dotted if imp.module == top else imp.module)
            if it == me or it not in layer or me not in layer:
                continue
            if layer[it] >= layer[me]:
                found.append(
                    f"{_rel(path, root)}:{imp.line} imports {dotted} (unit {it or top!r}, "
                    f"layer {layer[it]}) from unit {me or top!r} (layer {layer[me]})"
                )
    return found


def all_problems(root: Path, reexporting: set[str] = REEXPORTING) -> list[str]:
    """What rule 8 finds: modules without ``__all__``, and names in a module's ``__all__`` that
    it does not define itself (or, in a package's ``__init__.py``, neither define nor import)."""
    found = []
    for path in python_files(root):
        rel = _rel(path, root)
        tree = ast.parse(path.read_text(encoding="utf-8"))
        defined, imported, names = set(), set(), None
        for node in tree.body:
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef):
                defined.add(node.name)
            elif isinstance(node, ast.Assign | ast.AnnAssign):
                targets = node.targets if isinstance(node, ast.Assign) else [node.target]
                for t in targets:
                    if isinstance(t, ast.Name):
                        defined.add(t.id)
                        if t.id == "__all__" and node.value is not None:
                            names = [ast.literal_eval(e) for e in node.value.elts]  # type: ignore[attr-defined]
            elif isinstance(node, ast.Import | ast.ImportFrom):
                imported |= {(a.asname or a.name).split(".")[0] for a in node.names}
            elif isinstance(node, ast.If):  # if TYPE_CHECKING: the API's names for checkers
                for sub in ast.walk(node):
                    if isinstance(sub, ast.ImportFrom):
                        imported |= {a.asname or a.name for a in sub.names}
        if names is None:
            found.append(f"{rel} has no __all__")
            continue
        if "__getattr__" in defined:  # a lazy package: the names its __getattr__ looks up
            imported |= {
                c.value
                for c in ast.walk(tree)
                if isinstance(c, ast.Constant) and isinstance(c.value, str)
            }
        reexports = path.name == "__init__.py" or rel in reexporting
        own = defined | imported if reexports else defined
        found += [f"{rel}: __all__ names {n!r}, not its own" for n in names if n not in own]
    return found


_PATH = re.compile(r"tt_viz(?:/[\w.]+)*/?")


def layout_section(readme: str) -> list[str]:
    """The lines of a document's ``## Layout`` section, up to the next heading."""
    lines = readme.splitlines()
    start = lines.index("## Layout") + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("#")), len(lines))
    return lines[start:end]


def layout_problems(readme: str, root: Path) -> list[str]:
    """What rule 5 finds wrong with ``readme`` for the package folder ``root``."""
    section = layout_section(readme)
    entries: dict[str, str] = {}  # head path -> the entry's text
    head = None
    for line in section:
        words = line.split()
        if words and words[0].startswith("tt_viz/"):
            head = words[0]
            entries[head] = entries.get(head, "") + " " + line
        elif head is not None:
            entries[head] += " " + line
    named = {m.rstrip(".") for line in section for m in _PATH.findall(line)}

    problems = []
    for path in sorted(named):
        on_disk = root.parent / path
        if not (on_disk.is_dir() if path.endswith("/") else on_disk.exists()):
            problems.append(f"{path} is named in the layout but does not exist")
    folders = sorted({p.parent for p in python_files(root)})
    for folder in folders:
        rel = _rel(folder, root) + "/"
        if folder != root and rel not in named:
            problems.append(f"{rel} is not named in the layout")
    for path in python_files(root):
        if path.name == "__init__.py":
            continue
        rel = _rel(path, root)
        entry = entries.get(_rel(path.parent, root) + "/", "")
        by_name = re.search(rf"(?<![\w./]){re.escape(path.name)}(?!\w)", entry)
        if rel not in named and not by_name:
            problems.append(f"{rel} is not named in the layout")
    return problems


# ---------------------------------------------------------------------------- the package


def test_rerun_only_under_viz():
    found = foreign_imports(PACKAGE, "rerun", lambda rel: rel.startswith("tt_viz/viz/"))
    assert not found, "rerun imported outside tt_viz/viz/:\n" + "\n".join(found)


def test_click_only_in_cli():
    found = foreign_imports(PACKAGE, "click", lambda rel: rel.startswith("tt_viz/cli/"))
    assert not found, "click imported outside tt_viz/cli/:\n" + "\n".join(found)


def test_no_import_cycle():
    cycles = import_cycles(import_graph(PACKAGE))
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_no_module_over_600_lines():
    found = long_files(PACKAGE)
    assert not found, (
        f"modules over {MAX_LINES} lines, text files over {MAX_TEXT_LINES}:\n" + "\n".join(found)
    )


def test_at_most_six_modules_at_the_top():
    top = top_modules(PACKAGE)
    assert len(top) <= MAX_TOP_MODULES, f"{len(top)} modules at tt_viz/'s top: {top}"


def test_packages_in_layers():
    found = layer_violations(PACKAGE)
    assert not found, "imports against the layers (LAYERS, lowest first):\n" + "\n".join(found)


def test_every_module_has_all_naming_its_own():
    found = all_problems(PACKAGE)
    assert not found, "__all__:\n" + "\n".join(found)


def test_architecture_layout_names_every_module():
    doc = REPO / "docs" / "architecture.md"
    problems = layout_problems(doc.read_text(encoding="utf-8"), PACKAGE)
    assert not problems, "docs/architecture.md ## Layout:\n" + "\n".join(problems)


def test_import_graph_sees_the_package():
    """The checkers read the real package (a guard against a wrong root passing vacuously)."""
    graph = import_graph(PACKAGE)
    assert {"tt_viz", "tt_viz.cli", "tt_viz.viz", "tt_viz.pipeline"} <= set(graph)
    assert sum(len(to) for to in graph.values()) > 50
    assert foreign_imports(PACKAGE, "rerun", lambda rel: False)  # viz does import rerun
    assert foreign_imports(PACKAGE, "click", lambda rel: False)  # the cli does import click


# ---------------------------------------------------------------------------- the checkers


def _tree(tmp_path: Path, files: dict[str, str]) -> Path:
    for rel, text in files.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text, encoding="utf-8")
    return tmp_path / "tt_viz"


def test_foreign_imports_finds_every_form(tmp_path):
    root = _tree(
        tmp_path,
        {
            "tt_viz/__init__.py": "",
            "tt_viz/cli.py": "import click\n",
            "tt_viz/a.py": "import click.testing as ct\n",
            "tt_viz/b.py": "def f():\n    from click import echo\n",
            "tt_viz/c.py": "import importlib\nm = importlib.import_module('rerun.blueprint')\n",
            "tt_viz/d.py": "import clicker, rerun_cli\n",  # other packages, not flagged
            "tt_viz/viz/__init__.py": "import rerun as rr\n",
            "tt_viz/viz/x.py": "from rerun import blueprint\n",
        },
    )
    click = foreign_imports(root, "click", lambda rel: rel == "tt_viz/cli.py")
    assert click == ["tt_viz/a.py:1 imports click.testing", "tt_viz/b.py:2 imports click"]
    rerun = foreign_imports(root, "rerun", lambda rel: rel.startswith("tt_viz/viz/"))
    assert rerun == ["tt_viz/c.py:2 imports rerun.blueprint"]
    assert len(foreign_imports(root, "rerun", lambda rel: False)) == 3


def test_import_cycles_found_and_reported(tmp_path):
    root = _tree(
        tmp_path,
        {
            "tt_viz/__init__.py": "",
            "tt_viz/top.py": "from tt_viz.viz import replay\n",  # into the cycle, not part of it
            "tt_viz/viz/__init__.py": "",
            "tt_viz/viz/inspect.py": "def f():\n    from .replay import g\n",  # inside a function
            "tt_viz/viz/replay.py": "from tt_viz.viz.inspect import f\n",
            "tt_viz/p/__init__.py": "from . import q\n",
            "tt_viz/p/q.py": "import tt_viz.p.r\n",
            "tt_viz/p/r.py": "from .. import p\n",  # back to the package: a three-module cycle
            "tt_viz/ok.py": "import tt_viz.top, numpy\nfrom tt_viz.p.q import nothing\n",
        },
    )
    graph = import_graph(root)
    assert graph["tt_viz.viz.inspect"] == {"tt_viz.viz.replay"}
    assert graph["tt_viz.ok"] == {"tt_viz.top", "tt_viz.p.q"}
    assert import_cycles(graph) == [
        ["tt_viz.p", "tt_viz.p.q", "tt_viz.p.r", "tt_viz.p"],
        ["tt_viz.viz.inspect", "tt_viz.viz.replay", "tt_viz.viz.inspect"],
    ]
    (root / "viz" / "inspect.py").write_text("import json\n", encoding="utf-8")
    (root / "p" / "r.py").write_text("from . import q\n", encoding="utf-8")  # q <-> r still
    assert import_cycles(import_graph(root)) == [["tt_viz.p.q", "tt_viz.p.r", "tt_viz.p.q"]]


def test_long_files_found(tmp_path):
    root = _tree(
        tmp_path,
        {
            "tt_viz/__init__.py": "",
            "tt_viz/short.py": "x = 1\n" * 600,
            "tt_viz/sub/long.py": "x = 1\n" * 601,
            "tt_viz/data/notes.md": "line\n" * 701,
            "tt_viz/data/short.md": "line\n" * 700,
            "tt_viz/__pycache__/long.py": "x = 1\n" * 900,
        },
    )
    (root / "data" / "image.bin").write_bytes(bytes(range(256)) * 100)
    assert long_files(root) == ["tt_viz/data/notes.md: 701 lines", "tt_viz/sub/long.py: 601 lines"]


def test_layer_violations_found(tmp_path):
    root = _tree(
        tmp_path,
        {
            "tt_viz/__init__.py": "from tt_viz.up import x\n",
            "tt_viz/low/__init__.py": "",
            "tt_viz/low/a.py": "import numpy\nfrom tt_viz.low import b\n",  # its own unit
            "tt_viz/low/b.py": "def f():\n    from tt_viz.up.c import g\n",  # upwards
            "tt_viz/side.py": "from tt_viz import low\nfrom tt_viz.low.a import numpy\n",
            "tt_viz/up/__init__.py": "from tt_viz.side import y\nfrom tt_viz import __version__\n",
            "tt_viz/up/c.py": "from tt_viz.low.b import f\nfrom tt_viz.stray import z\n",
            "tt_viz/stray.py": "",
        },
    )
    layers = (("low",), ("side", "other"), ("up",), ("",))
    assert layer_violations(root, layers) == [
        "unit 'stray' has no layer",
        "tt_viz/low/b.py:2 imports tt_viz.up.c.g (unit 'up', layer 2) from unit 'low' (layer 0)",
    ]
    layers = (("low",), ("up",), ("side",), ("",))
    assert layer_violations(root, layers)[1:] == [
        "tt_viz/low/b.py:2 imports tt_viz.up.c.g (unit 'up', layer 1) from unit 'low' (layer 0)",
        "tt_viz/up/__init__.py:1 imports tt_viz.side.y (unit 'side', layer 2) from unit 'up' "
        "(layer 1)",
    ]


def test_all_problems_found(tmp_path):
    root = _tree(
        tmp_path,
        {
            "tt_viz/__init__.py": "from tt_viz.a import f\n__all__ = ['f']\n",
            "tt_viz/a.py": "X = 1\ndef f(): ...\nclass C: ...\n__all__ = ['C', 'X', 'f']\n",
            "tt_viz/b.py": "from tt_viz.a import f\n__all__ = ['f']\n",
            "tt_viz/c.py": "def g(): ...\n",
            "tt_viz/d.py": "from os import path\n__all__ = ['path']\n",
        },
    )
    assert all_problems(root, {"tt_viz/d.py"}) == [
        "tt_viz/b.py: __all__ names 'f', not its own",
        "tt_viz/c.py has no __all__",
    ]


def test_layout_problems_found(tmp_path):
    root = _tree(
        tmp_path,
        {
            "tt_viz/__init__.py": "",
            "tt_viz/cli.py": "",
            "tt_viz/new.py": "",
            "tt_viz/io/__init__.py": "",
            "tt_viz/io/frames.py": "",
            "tt_viz/io/tracks.py": "",
            "tt_viz/model/__init__.py": "",
            "tt_viz/model/gmr.py": "",
            "tt_viz/extra/__init__.py": "",
            "tt_viz/extra/thing.py": "",
        },
    )
    readme = "\n".join(
        [
            "# x",
            "## Layout",
            "",
            "    tt_viz/io/       frames.py: readers, and gmr.py (in another folder's entry)",
            "                     tracks.py",
            "    tt_viz/model/    the model",
            "    tt_viz/cli.py    the commands; see tt_viz/gone.py and tt_viz/frames.py.",
            "    tt_viz/extra/thing.py",
            "",
            "## Next",
            "    tt_viz/new.py  (outside the section: does not count)",
        ]
    )
    assert layout_problems(readme, root) == [
        "tt_viz/frames.py is named in the layout but does not exist",
        "tt_viz/gone.py is named in the layout but does not exist",
        "tt_viz/extra/ is not named in the layout",
        "tt_viz/model/gmr.py is not named in the layout",
        "tt_viz/new.py is not named in the layout",
    ]
    fixed = readme.replace("the model", "the model: gmr.py")
    extra = "    tt_viz/extra/  thing.py\n    tt_viz/new.py"
    fixed = fixed.replace("    tt_viz/extra/thing.py", extra)
    fixed = fixed.replace(" and tt_viz/frames.py.", ".").replace("see tt_viz/gone.py", "see")
    assert layout_problems(fixed, root) == []
    # the folder's entry gone: its module is no longer covered
    assert layout_problems(fixed.replace("tt_viz/model/ ", "tt_viz/other/"), root) == [
        "tt_viz/other/ is named in the layout but does not exist",
        "tt_viz/model/ is not named in the layout",
        "tt_viz/model/gmr.py is not named in the layout",
    ]
