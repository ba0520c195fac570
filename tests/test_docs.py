"""The guides a reader meets stay usable: every relative link in the README and docs/ resolves (file
and heading), and the pages a reader starts from stay short."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.helpers import ROOT

PAGES = sorted([ROOT / "README.md", ROOT / "CHANGELOG.md", *(ROOT / "docs").rglob("*.md")])
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"```.*?```", re.S)


def _anchors(page: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation but '-' and '_' dropped, spaces to '-'."""
    found = set()
    for line in FENCE.sub("", page.read_text()).splitlines():
        if line.startswith("#"):
            text = re.sub(r"[^\w\- ]", "", line.lstrip("#").strip().lower())
            found.add(text.replace(" ", "-"))
    return found


def _links(page: Path) -> list[str]:
    return [t for t in LINK.findall(FENCE.sub("", page.read_text())) if not re.match(r"[a-z]+:", t)]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves_to_a_file_and_heading(page):
    broken = []
    for link in _links(page):
        path, _, anchor = link.partition("#")
        target = (page.parent / path).resolve() if path else page
        if not target.exists():
            broken.append(
                f"{link} (no file {target.relative_to(ROOT) if target.is_relative_to(ROOT) else target})"
            )
        elif anchor and target.suffix == ".md" and anchor not in _anchors(target):
            broken.append(f"{link} (no heading #{anchor} in {target.relative_to(ROOT)})")
    assert not broken, broken


def test_the_anchor_rule_is_githubs():
    page = ROOT / "docs" / "experiments" / "know-before-you-drive.md"
    assert (
        "know-before-you-drive-why-direct-spun-the-car-and-the-offline-score-that-predicts-the-drive-issue-38"
        in _anchors(page)
    )


@pytest.mark.parametrize("page", ["README.md", "docs/experiments/index.md"])
def test_the_pages_a_reader_starts_from_stay_under_fifteen_kilobytes(page):
    assert (ROOT / page).stat().st_size <= 15 * 1024
