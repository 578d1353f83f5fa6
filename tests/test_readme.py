"""The README and the docs: their Python examples run as written, their relative links lead somewhere, and the
README stays short enough to be read first."""

import glob
import json
import os
import re

import pytest

from _reference import load_benchmark

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
README = os.path.join(ROOT, "README.md")
DOCS = sorted(glob.glob(os.path.join(ROOT, "docs", "*.md")))
PAGES = [README] + DOCS
README_MAX_LINES = 160

PYTHON_BLOCK = re.compile(r"^```python\n(.*?)^```", flags=re.S | re.M)
# [text](target) and ![alt](target); the target ends at whitespace or ")" (an optional "title" may follow).
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def _name(page: str) -> str:
    return os.path.relpath(page, ROOT)


def _python_blocks(page: str) -> list[str]:
    with open(page, encoding="utf-8") as handle:
        return PYTHON_BLOCK.findall(handle.read())


def _links(page: str) -> list[str]:
    """The link targets of a Markdown page, outside code (a link inside backticks is an example, not a link)."""
    with open(page, encoding="utf-8") as handle:
        text = handle.read()
    text = re.sub(r"^```.*?^```", "", text, flags=re.S | re.M)
    # A code span becomes a word: "[`x.md`](x.md)" stays a link, "`[a](b)`" is no longer one.
    text = re.sub(r"``.+?``|`[^`\n]+`", "code", text)
    return LINK.findall(text)


def _anchors(page: str) -> set[str]:
    """GitHub's anchors of a page's headings: lower case, punctuation dropped, spaces to hyphens, repeats numbered."""
    with open(page, encoding="utf-8") as handle:
        text = re.sub(r"^```.*?^```", "", handle.read(), flags=re.S | re.M)
    anchors, seen = set(), {}
    for heading in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
        count = seen.get(slug, 0)
        seen[slug] = count + 1
        anchors.add(slug if count == 0 else f"{slug}-{count}")
    return anchors


PAGES_WITH_PYTHON = [page for page in PAGES if _python_blocks(page)]


def test_the_readme_has_a_python_example():
    assert README in PAGES_WITH_PYTHON, "the README has no Python example"


@pytest.mark.slow
@pytest.mark.parametrize("page", PAGES_WITH_PYTHON, ids=_name)
def test_python_blocks_run(page):
    """A page's blocks run in order in one namespace, as a reader would paste them."""
    namespace = {"__name__": "__main__"}
    for number, block in enumerate(_python_blocks(page), start=1):
        exec(compile(block, f"{_name(page)} (python block {number})", "exec"), namespace)


@pytest.mark.parametrize("page", PAGES, ids=_name)
def test_relative_links_point_at_existing_files(page):
    folder = os.path.dirname(page)
    broken = []
    for target in _links(page):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, flags=re.I):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        resolved = os.path.normpath(os.path.join(folder, path)) if path else page
        if not os.path.exists(resolved):
            broken.append(f"{target} (no {os.path.relpath(resolved, ROOT)})")
        elif anchor and resolved.endswith(".md") and anchor not in _anchors(resolved):
            broken.append(f"{target} (no heading #{anchor} in {os.path.relpath(resolved, ROOT)})")
    assert not broken, f"{_name(page)}: broken links: {broken}"


def test_the_link_checker_sees_links():
    links = _links(README)
    assert "docs/equations.md" in links and "docs/tuning_two_obstacles.png" in links, links


def test_every_docs_page_links_back_to_the_readme():
    for page in DOCS:
        if os.path.basename(page) == "equations.md":  # the derivation stands alone
            continue
        assert "../README.md" in _links(page), f"{_name(page)} does not link back to the README"


def test_the_readme_is_short():
    with open(README, encoding="utf-8") as handle:
        count = len(handle.read().splitlines())
    assert count <= README_MAX_LINES, f"README.md has {count} lines (at most {README_MAX_LINES}): move detail to docs/"


def _performance_table():
    return load_benchmark("performance_table")


def test_the_readme_performance_table_is_the_benchmarks_output():
    """Every figure of the README's speed table is one `benchmarks/performance_table.py` stored, rendered as is."""
    table = _performance_table()
    stored = table.newest()
    assert stored is not None, "no benchmarks/results/performance-*.json: run benchmarks/performance_table.py"
    with open(stored) as handle:
        results = json.load(handle)
    expected = table.render(results, os.path.relpath(stored, ROOT))
    with open(README, encoding="utf-8") as handle:
        text = handle.read()
    assert expected in text, ("README.md's performance table is not the rendering of "
                              f"{os.path.relpath(stored, ROOT)}: run `python benchmarks/performance_table.py "
                              f"--render {os.path.relpath(stored, ROOT)}`")
    assert table.replace_block(text, expected) == text  # one block, between the markers


def test_the_performance_table_says_when_a_target_is_missed():
    table = _performance_table()
    with open(table.newest()) as handle:
        results = json.load(handle)
    results["gradient"][0] = dict(results["gradient"][0], forward_s=1.0, forward_backward_s=2.5)
    assert "| 2.5 (1.00 s forward) | <= 3 | met |" in table.render(results, "x.json")
    results["gradient"][0] = dict(results["gradient"][0], forward_backward_s=3.5)
    assert "| 3.5 (1.00 s forward) | <= 3 | **not met** |" in table.render(results, "x.json")
