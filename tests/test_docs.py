"""The documentation holds together: README.md is a front page, and every relative link in it
and in docs/*.md leads to a file that exists and, with ``#anchor``, to a heading of that file."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
#: README.md stays a front page: what a first visit needs, the rest in docs/.
README_MAX_LINES = 220

PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]

_FENCE = re.compile(r"^\s*(```|~~~)")
_CODE_SPAN = re.compile(r"(`+).*?\1", re.DOTALL)
_LINK = re.compile(r"!?\[(?:[^\[\]]|\[[^\]]*\])*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
_SCHEME = re.compile(r"^[a-zA-Z][a-zA-Z0-9+.-]*:")


def prose_lines(path: Path) -> list[tuple[int, str]]:
    """(line number, text) of the lines outside fenced code blocks."""
    out = []
    fenced = False
    for number, line in enumerate(path.read_text(encoding="utf-8").splitlines(), start=1):
        if _FENCE.match(line):
            fenced = not fenced
            continue
        if not fenced:
            out.append((number, line))
    return out


def slug(heading: str) -> str:
    """GitHub's anchor for a heading: the text of its links and code, lower case, punctuation
    other than ``-`` and ``_`` removed, spaces made hyphens."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)
    text = text.replace("`", "").lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every heading anchor of a Markdown file (repeated headings get -1, -2, ... as on GitHub)."""
    seen: dict[str, int] = {}
    out = set()
    for _, line in prose_lines(path):
        m = _HEADING.match(line)
        if not m:
            continue
        base = slug(m.group(2))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


def links(path: Path) -> list[tuple[int, str]]:
    """(line number, target) of every Markdown link and image outside code (a link's text may
    run over a line break)."""
    lines = dict(prose_lines(path))
    n = max(lines, default=0)
    text = "\n".join(lines.get(k, "") for k in range(1, n + 1))
    # code spans do not cross blank lines: blank them out paragraph by paragraph, keeping every
    # character's position (and so its line number)
    text = "\n\n".join(
        _CODE_SPAN.sub(lambda m: re.sub(r"[^\n]", " ", m.group(0)), para)
        for para in text.split("\n\n")
    )
    return [(text.count("\n", 0, m.start()) + 1, m.group(1)) for m in _LINK.finditer(text)]


def broken_links(path: Path) -> list[str]:
    """What is wrong with the relative links of ``path``, one line each."""
    problems = []
    for number, target in links(path):
        if _SCHEME.match(target):
            continue  # http:, https:, mailto: ... are not checked here
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        where = f"{path.relative_to(ROOT)}:{number}: {target}"
        if not dest.exists():
            problems.append(f"{where}: no such file {dest.relative_to(ROOT)}")
            continue
        if anchor and dest.suffix == ".md" and anchor not in anchors(dest):
            problems.append(f"{where}: no heading with the anchor #{anchor}")
    return problems


@pytest.mark.parametrize("path", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_and_anchors_exist(path: Path) -> None:
    assert broken_links(path) == []


def test_readme_is_a_front_page() -> None:
    n = len((ROOT / "README.md").read_text(encoding="utf-8").splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines; move detail into docs/"


def test_readme_links_every_docs_page() -> None:
    linked = {
        (ROOT / target.partition("#")[0]).resolve()
        for _, target in links(ROOT / "README.md")
        if not _SCHEME.match(target)
    }
    missing = [p.name for p in PAGES[1:] if p.resolve() not in linked]
    assert missing == []


def test_the_checks_find_broken_links(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(f"{__name__}.ROOT", tmp_path)
    (tmp_path / "a.md").write_text(
        "# Page A\n\n## The `x` section: done\n\n"
        "[ok](b.md#title-here) [ok](#the-x-section-done) [ok](https://example.org/none)\n"
        "[a link over\ntwo lines](nothing.md) `code over\ntwo lines [x](none.md)`\n"
        "`[not a link](nowhere.md)`\n```\n[in code](nowhere.md)\n```\n"
        "[bad file](missing.md) [bad anchor](b.md#nope) [bad here](#page-b)\n"
    )
    (tmp_path / "b.md").write_text("# Title, here!\n")
    problems = broken_links(tmp_path / "a.md")
    assert [p.split(": ")[1] for p in problems] == [
        "nothing.md",
        "missing.md",
        "b.md#nope",
        "#page-b",
    ]
    assert problems[0].startswith("a.md:6: ")
