"""The user documents: a short README, the reference in docs/, links that resolve, every command
line option documented, nothing that names a folder beside the repository, and the README's
library snippet runs."""

from __future__ import annotations

import re
import subprocess
import sys
import unicodedata
from pathlib import Path

import click
import pytest

from tt_viz.cli import main

REPO = Path(__file__).resolve().parents[1]
README = REPO / "README.md"
DOCS = REPO / "docs"
EXPECTED_DOCS = (
    "architecture.md",
    "batch.md",
    "benchmarks.md",
    "cli.md",
    "formats.md",
    "model.md",
    "tracking.md",
    "viewer.md",
)
# What a user reads: the README, the changelog, docs/, and the READMEs of shipped folders.
USER_DOCS = sorted(
    {README, REPO / "CHANGELOG.md", *DOCS.glob("*.md"), *REPO.glob("*/README.md")}
    | {*REPO.glob("tt_viz/data/README.md")}
)
# Machine-specific absolute paths (an example's /data/sessions on a cluster is fine).
MACHINE_PATH = re.compile(r"(?<![\w.])/(?:work|home|root|Users|tmp/pytest)[/\w]")


def _text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def test_readme_is_a_short_page():
    n = len(_text(README).splitlines())
    assert n <= 300, f"README.md has {n} lines (at most 300)"


def test_the_reference_is_in_docs():
    assert sorted(p.name for p in DOCS.glob("*.md")) == sorted(EXPECTED_DOCS)
    readme = _text(README)
    for name in EXPECTED_DOCS:
        assert f"](docs/{name})" in readme, f"README.md does not link docs/{name}"
    assert "](CHANGELOG.md)" in readme


def test_no_user_document_needs_a_folder_beside_the_repository():
    assert len(USER_DOCS) >= len(EXPECTED_DOCS) + 2
    for path in USER_DOCS:
        text = _text(path)
        rel = path.relative_to(REPO)
        assert "../shared" not in text and "shared/data" not in text, f"{rel} names ../shared"
        found = MACHINE_PATH.findall(text)
        assert not found, f"{rel} names machine paths: {found}"


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = heading.strip().lstrip("#").strip().lower()
    # letters, numbers, spaces, hyphens and underscores are kept; spaces become hyphens
    kept = (c for c in text if c in " -_" or unicodedata.category(c)[0] in "LN")
    return "".join(kept).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    out, fenced = set(), False
    for line in _text(path).splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and line.startswith("#"):
            out.add(slug(line.lstrip("#")))
    return out


_LINK = re.compile(r"\]\(([^)\s]+)\)")


def test_slug():
    assert slug("## 2. The tissue frame (`tt_viz.tissue`, `tt_viz.layout`)") == (
        "2-the-tissue-frame-tt_viztissue-tt_vizlayout"
    )
    assert slug("### Depth and camera: `depth/` and `poses_bounds.npy`") == (
        "depth-and-camera-depth-and-poses_boundsnpy"
    )
    assert slug("The tracker: `--tracker`, `--device`") == "the-tracker---tracker---device"


def test_links_resolve():
    """Every relative link of a user document names a file that exists, and its #anchor a
    heading of that file."""
    problems = []
    for path in USER_DOCS:
        for target in _LINK.findall(_text(path)):
            if re.match(r"[a-z]+:", target):  # https:, mailto:
                continue
            file, _, anchor = target.partition("#")
            dest = (path.parent / file).resolve() if file else path
            if not dest.exists():
                problems.append(f"{path.relative_to(REPO)}: {target} (no such file)")
            elif anchor and dest.suffix == ".md" and anchor not in anchors(dest):
                problems.append(f"{path.relative_to(REPO)}: {target} (no such heading)")
    assert not problems, "\n".join(problems)


def _synopses() -> dict[str, str]:
    """docs/cli.md's synopsis of each command: the indented block that starts with it."""
    out: dict[str, str] = {}
    lines = _text(DOCS / "cli.md").splitlines()
    for i, line in enumerate(lines):
        m = re.match(r"    tt-viz ([a-z-]+) ", line)
        if m and m.group(1) not in out:
            block = [line]
            for nxt in lines[i + 1 :]:
                if not nxt.startswith("     "):
                    break
                block.append(nxt)
            out[m.group(1)] = " ".join(block)
    return out


def test_cli_md_documents_every_command_and_option():
    """Each command has a synopsis in docs/cli.md naming each of its (visible) options, by one of
    its names, and nothing else."""
    synopses = _synopses()
    assert sorted(synopses) == sorted(main.commands)
    for name, command in main.commands.items():
        options = [
            {*p.opts, *p.secondary_opts} - {"--help"}
            for p in command.params
            if isinstance(p, click.Option) and not p.hidden
        ]
        written = set(re.findall(r"(?<![\w-])--?[a-z][a-z0-9-]*", synopses[name]))
        missing = [sorted(names) for names in options if not names & written]
        unknown = sorted(written - set().union(*options))
        assert not missing and not unknown, f"tt-viz {name}: missing {missing}, unknown {unknown}"
        assert f"## `tt-viz {name}`" in _text(DOCS / "cli.md")


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


@pytest.mark.slow
def test_the_readme_library_snippet_runs(tmp_path):
    """The README's snippet, on session folders like those it names (smaller ones)."""
    (snippet,) = _python_blocks(_text(README))
    written = subprocess.run(
        [
            sys.executable,
            str(REPO / "examples" / "make_synthetic_sessions.py"),
            *("--out", "sessions", "--sessions", "3", "--n-frames", "24"),
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert written.returncode == 0, written.stderr
    proc = subprocess.run(
        [sys.executable, "-c", snippet],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr
    position, angle = (float(v) for v in proc.stdout.split())
    assert 0 < position < 50 and 0 < angle < 20
