"""The README and the docs as a front door: links that resolve, the experiments' table blocks intact,
Python snippets that parse."""

from __future__ import annotations

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "results" / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def broken_links(path: Path) -> list[str]:
    """Relative Markdown links of `path` whose target does not exist."""
    out = []
    for link in LINK.findall(path.read_text()):
        if link.startswith(("http://", "https://", "mailto:", "#")):
            continue
        if not (path.parent / link.split("#")[0]).exists():
            out.append(link)
    return out


def marker_problems(text: str, names) -> list[str]:
    """Each experiment's begin marker once, then its end marker once after it (`names`: experiment
    names, or (name, benchmark version) pairs for the blocks of one version)."""
    from fvla_drake.experiments import readme_markers
    problems = []
    for name in names:
        begin, end = readme_markers(*name) if isinstance(name, tuple) else readme_markers(name)
        if text.count(begin) != 1 or text.count(end) != 1:
            problems.append(f"{name}: {text.count(begin)} begin and {text.count(end)} end markers")
        elif text.index(begin) > text.index(end):
            problems.append(f"{name}: end marker before begin marker")
    return problems


def python_blocks(text: str) -> list[str]:
    return re.findall(r"```python\n(.*?)```", text, flags=re.S)


@pytest.mark.parametrize("path", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(path):
    assert broken_links(path) == []


def test_a_broken_link_is_found(tmp_path):
    page = tmp_path / "page.md"
    (tmp_path / "there.md").write_text("x")
    page.write_text("[ok](there.md) [gone](missing/file.md) [web](https://example.org)")
    assert broken_links(page) == ["missing/file.md"]


def test_the_readme_holds_each_main_table_block_once():
    from fvla_drake.experiments import README_TABLES
    blocks = [(name, 1) for name in README_TABLES] + [("main_table", 2)]     # v1's tables and v2's beside them
    assert marker_problems((ROOT / "README.md").read_text(), blocks) == []
    assert marker_problems("<!-- /experiments:main_table -->\n<!-- experiments:main_table -->\n",
                           ["main_table"]) == ["main_table: end marker before begin marker"]
    assert marker_problems("", ["main_table"]) == ["main_table: 0 begin and 0 end markers"]


def test_the_readme_python_snippets_parse():
    blocks = python_blocks((ROOT / "README.md").read_text())
    assert blocks, "the README shows the Python API"
    for block in blocks:
        ast.parse(block)
    with pytest.raises(SyntaxError):
        ast.parse(python_blocks("```python\nprint(\n```")[0])
