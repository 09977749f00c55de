"""The docs point at files that exist: every relative Markdown link and every benchmark result
named in README.md and docs/*.md (results move into dated folders; a renamed one must not
leave a dead path behind)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), *sorted((ROOT / "docs").glob("*/*.md")),
         ROOT / "bench" / "results" / "README.md"]
LINK = re.compile(r"\]\(([^)#\s]+)(?:#[^)]*)?\)")
RESULT = re.compile(r"bench/results/[0-9]{4}-[0-9]{2}-[0-9]{2}/[A-Za-z0-9_.\-]+\.json")


@pytest.mark.parametrize("page", [p for p in PAGES if p.exists()], ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_and_result_path_exists(page):
    text = page.read_text()
    missing = []
    for target in LINK.findall(text):
        if re.match(r"[a-z]+:", target):        # http:, https:, mailto:
            continue
        if not (page.parent / target).exists():
            missing.append(target)
    for path in RESULT.findall(text):
        if not (ROOT / path).exists():
            missing.append(path)
    assert not missing, f"{page.relative_to(ROOT)} names what is not there: {sorted(set(missing))}"
