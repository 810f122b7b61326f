"""The Markdown pages: every relative link points at a file that exists, every page of docs/ opens by
saying who it is for, and docs/operations.md's Settings table has every setting."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from service.procs import REPO

PAGES = sorted([REPO / "README.md", REPO / "deploy" / "README.md", *(REPO / "docs").glob("*.md")])
LINK = re.compile(r"\]\(([^)\s]+)\)|src=\"([^\"]+)\"")


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_resolve(page: Path) -> None:
    text = page.read_text(encoding="utf-8")
    broken = []
    for m in LINK.finditer(text):
        target = (m.group(1) or m.group(2)).split("#", 1)[0]
        if not target or re.match(r"[a-z]+:", target):
            continue
        if not (page.parent / target).exists():
            broken.append(target)
    assert not broken, f"{page.relative_to(REPO)} links to missing files: {broken}"


@pytest.mark.parametrize("page", sorted((REPO / "docs").glob("*.md")), ids=lambda p: p.name)
def test_each_page_says_who_it_is_for(page: Path) -> None:
    first = page.read_text(encoding="utf-8").split("\n\n", 2)[1]
    assert first.startswith("For "), f"docs/{page.name} should open with who it is for: {first[:80]!r}"


def test_every_setting_is_in_the_operations_table() -> None:
    from service.config import Settings

    text = (REPO / "docs" / "operations.md").read_text(encoding="utf-8").split("\n## Settings", 1)[1]
    missing = [f"MODNN_{name.upper()}" for name in Settings.model_fields if f"`MODNN_{name.upper()}`" not in text]
    assert not missing, f"docs/operations.md's Settings table lacks {missing}"
