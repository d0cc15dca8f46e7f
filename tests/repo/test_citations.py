"""Every document the project cites is in the repository, and every section it points at exists.

A citation is any mention of a `.md`, `.rst`, `.tex` or `.pdf` path in any project file (code, comments,
docstrings, help texts, YAML, docs). It must name a file of the repository, from the root or from the citing
file's folder; a `#section` after a Markdown path must be one of that file's headings (GitHub's anchors). The
only other names allowed are the reports drivekit itself writes (OUTPUT_NAMES). A path that climbs out of the
repository (`../somewhere/`), or to a folder it does not hold, is refused too.
"""
from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

from helpers import ROOT

TEXT_SUFFIXES = {".py", ".md", ".rst", ".txt", ".yaml", ".yml", ".toml", ".cfg", ".ini", ".sh", ".proto", ".json"}
SKIP_DIRS = {".git", ".venv", "venv", "__pycache__", ".pytest_cache", "build", "dist", "node_modules"}
# reports drivekit writes into an output folder: mentioned as names, not cited as documents
OUTPUT_NAMES = {"openloop.md", "summary.md", "results.md", "compare.md",  # compare.md: scripts/compare_eval.py
                "closed_loop_bev.md"}  # drivekit distill eval-bev

CITATION = re.compile(
    r"(?<![\w/.:-])"                       # start of a path token (not inside a word, a path or a URL)
    r"(?P<path>[\w./-]*[\w-]\.(?:md|rst|tex|pdf))"
    r"(?P<anchor>#[\w-]+)?"
    r"(?![\w-])(?![.(\[][A-Za-z_])(?!\s*=[^=])"  # not an attribute such as `self.md.codecs` or `self.md = ...`
)
CLIMB_OUT = re.compile(r"(?<![\w.])(?:\.\./)+[\w./-]*")


def project_files(root: Path = ROOT) -> list[Path]:
    """Text files of the checkout: git's tracked and not-ignored files, else a walk of the tree."""
    try:
        out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard", "-z"], cwd=root,
                             capture_output=True, check=True).stdout.decode()
        paths = [root / p for p in out.split("\0") if p]
    except (OSError, subprocess.CalledProcessError):
        paths = [p for p in root.rglob("*") if not SKIP_DIRS & set(p.relative_to(root).parts)]
    files = []
    for p in paths:
        if p.is_file() and (p.suffix in TEXT_SUFFIXES or p.parent.name == ".ci"):
            files.append(p)
    return sorted(files)


def github_anchor(heading: str) -> str:
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(md: Path) -> set[str]:
    out, fenced = set(), False
    for line in md.read_text(errors="replace").splitlines():
        if line.startswith("```"):
            fenced = not fenced
        elif not fenced and (m := re.match(r"#{1,6}\s+(.*)", line)):
            out.add(github_anchor(m.group(1)))
    return out


def broken_citations(root: Path = ROOT) -> list[str]:
    """'file:line: problem' for every citation that a reader of the repository could not follow."""
    root = root.resolve()
    problems = []
    for f in project_files(root):
        if f.resolve() == Path(__file__).resolve():
            continue  # this file plants broken citations on purpose (the tests below)
        text = f.read_text(errors="replace")
        if "\0" in text:
            continue
        rel = f.relative_to(root)
        for no, line in enumerate(text.splitlines(), 1):
            for m in CLIMB_OUT.finditer(line):
                target = (f.parent / m.group(0)).resolve()
                if not target.is_relative_to(root):
                    problems.append(f"{rel}:{no}: {m.group(0)} points outside the repository")
                elif not target.exists():
                    problems.append(f"{rel}:{no}: {m.group(0)} is not in the repository")
            for m in CITATION.finditer(line):
                path, anchor = m.group("path"), m.group("anchor")
                if Path(path).name in OUTPUT_NAMES:
                    continue
                target = next((t for t in ((root / path), (f.parent / path)) if t.resolve().is_file()
                               and t.resolve().is_relative_to(root)), None)
                if target is None:
                    problems.append(f"{rel}:{no}: cites {path}, which is not in the repository")
                elif anchor and target.suffix == ".md" and anchor[1:] not in anchors(target):
                    problems.append(f"{rel}:{no}: cites {path}{anchor}, but {path} has no such section")
    return problems


def test_every_cited_document_is_in_the_repository():
    problems = broken_citations()
    assert not problems, "citations a reader cannot follow:\n" + "\n".join(problems)


def test_the_scan_reads_the_project_and_its_citations():
    # the scan must see the docs and the citations into them, or the test above would pass on nothing
    files = {str(p.relative_to(ROOT)) for p in project_files()}
    assert {"docs/design.md", "docs/reference.md", "distill/losses.py", "cli/distill_cmds.py"} <= files
    line = (ROOT / "distill/losses.py").read_text().splitlines()[0]
    assert [m.group("path") + (m.group("anchor") or "") for m in CITATION.finditer(line)] == \
        ["docs/reference.md#driveadapter-losses"]
    assert "driveadapter-losses" in anchors(ROOT / "docs/reference.md")


def test_output_names_are_written_by_drivekit():
    # OUTPUT_NAMES may only hold names the code writes, so the exception cannot hide a real citation
    code = "\n".join(p.read_text() for pkg in ("distill", "cli", "datatools", "scripts") for p in (ROOT / pkg).rglob("*.py"))
    for name in OUTPUT_NAMES:
        assert f'"{name}"' in code, f"{name} is in OUTPUT_NAMES but no code writes it"


@pytest.mark.parametrize("text, problem", [
    ("# see notes/PLAN.md for the numbers\n", "cites notes/PLAN.md"),
    ('"""Losses (docs/guide.md#no-such-part)."""\n', "has no such section"),
    ("help='defaults from ../elsewhere/TABLE.md'\n", "points outside the repository"),
    ("# a one-off ../notes/ folder\n", "points outside the repository"),
])
def test_the_scan_catches_a_planted_citation(tmp_path, text, problem):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "guide.md").write_text("# Guide\n\n## Real part\n")
    (tmp_path / "mod.py").write_text(text)
    found = broken_citations(tmp_path)
    assert any(problem in p and p.startswith("mod.py:1:") for p in found), found


def test_the_scan_passes_what_a_reader_can_follow(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "docs" / "guide.md").write_text("# Guide\n\n## Real part (v2)\n\nSee [the top](../README.md).\n")
    (tmp_path / "README.md").write_text("# x\n")
    (tmp_path / "mod.py").write_text('"""See docs/guide.md#real-part-v2 and README.md; writes DIR/summary.md."""\n'
                                     "self.md = meta\nspec = self.md.get_chunk_spec()\n")
    assert broken_citations(tmp_path) == []
