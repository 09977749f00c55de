"""The docs point at what exists: every relative Markdown link (its heading too) and every benchmark result
named in README.md and docs/*.md (results move into dated folders; a renamed one must not
leave a dead path behind)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "docs").glob("*/*.md")),
         ROOT / "bench" / "results" / "README.md"]
LINK = re.compile(r"\]\(([^)#\s]*)(?:#([^)\s]*))?\)")
RESULT = re.compile(r"bench/results/[0-9]{4}-[0-9]{2}-[0-9]{2}/[A-Za-z0-9_.\-]+\.json")


def _anchors(page: Path) -> set[str]:
    """The heading anchors of a Markdown page, as GitHub makes them (lower case, punctuation
    dropped, spaces to hyphens), code blocks left out."""
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    return {re.sub(r"[^\w\- ]", "", h.strip().lower()).replace(" ", "-")
            for h in re.findall(r"^#+ (.+)$", text, flags=re.M)}


@pytest.mark.parametrize("page", [p for p in PAGES if p.exists()], ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_result_path_exists(page):
    text = page.read_text()
    missing = []
    for target, anchor in LINK.findall(text):
        if re.match(r"[a-z]+:", target):        # http:, https:, mailto:
            continue
        path = page.parent / target if target else page
        if not path.exists():
            missing.append(target)
        elif anchor and path.suffix == ".md" and anchor not in _anchors(path):
            missing.append(f"{target}#{anchor}")
    for path in RESULT.findall(text):
        if not (ROOT / path).exists():
            missing.append(path)
    assert not missing, f"{page.relative_to(ROOT)} names what is not there: {sorted(set(missing))}"
