"""The docs a newcomer reads: every relative link of README.md and docs/*.md points to a file of the repository,
and the two pages with a size budget keep to it (README.md at most 12 KB, docs/RESULTS.md at most 20 KB)."""

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\]\(([^)\s]+)\)")


def relative_links(page: Path):
    for target in LINK.findall(page.read_text()):
        if not re.match(r"[a-z]+:", target) and not target.startswith("#"):
            yield target.split("#")[0]


@pytest.mark.parametrize("page", PAGES, ids=[p.relative_to(ROOT).as_posix() for p in PAGES])
def test_every_relative_link_points_to_a_file(page):
    dead = [t for t in relative_links(page) if t and not (page.parent / t).exists()]
    assert not dead, f"{page.relative_to(ROOT)}: dead links {dead}"


@pytest.mark.parametrize("name, limit", [("README.md", 12_000), ("docs/RESULTS.md", 20_000)])
def test_page_sizes(name, limit):
    assert (ROOT / name).stat().st_size <= limit, f"{name}: {(ROOT / name).stat().st_size} bytes > {limit}"
