"""The README as a front page and the docs pages behind it: the generated performance page matches
its data, the README stays short and keeps the blocks .ci/run executes, and relative links resolve."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
CI_TAGS = ("setup", "main", "test")


def _ci_block(text: str, tag: str) -> str | None:
    """The fenced bash block after ``<!-- ci:tag -->``, read as .ci/run's awk reads it."""
    lines = text.splitlines()
    try:
        start = lines.index(f"<!-- ci:{tag} -->")
    except ValueError:
        return None
    body, inside = [], False
    for line in lines[start + 1 :]:
        if not inside and line.startswith("```bash"):
            inside = True
        elif inside and line.startswith("```"):
            return "\n".join(body)
        elif inside:
            body.append(line)
    return None


def test_performance_page_and_readme_table_are_generated_from_the_results(load_bench):
    make_docs = load_bench("make_docs")
    page = ROOT / "docs" / "performance.md"
    assert page.read_text() == make_docs.render(), "docs/performance.md is stale: run python bench/make_docs.py"
    readme = README.read_text()
    assert make_docs.update_readme(readme) == readme, "the README's results table is stale: run python bench/make_docs.py"


def test_every_result_file_appears_on_the_performance_page():
    page = (ROOT / "docs" / "performance.md").read_text()
    for path in (ROOT / "bench" / "results").glob("*.json"):
        assert f"`{path.name}`" in page, path.name


def test_readme_is_a_short_front_page_with_the_ci_blocks_on_its_first_screen():
    text = README.read_text()
    assert len(text.encode()) < 12 * 1024
    head = "\n".join(text.splitlines()[:60])
    for tag in CI_TAGS:
        assert f"<!-- ci:{tag} -->" in head, tag
        assert _ci_block(text, tag), tag
    assert _ci_block(text, "test") == ". .venv/bin/activate && ruff check . && python -m pytest -q"


def test_relative_links_in_readme_and_docs_resolve():
    pages = [README, *sorted((ROOT / "docs").glob("*.md"))]
    for page in pages:
        for target in re.findall(r"\]\(([^)\s]+)\)", page.read_text()):
            if re.match(r"[a-z]+:", target) or target.startswith("#"):
                continue
            path = (page.parent / target.split("#")[0]).resolve()
            assert path.exists(), f"{page.relative_to(ROOT)} links to missing {target}"
