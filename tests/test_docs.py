"""The README and docs/*.md link only files that exist, and never the project's internal shared folder."""
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")


def relative_links(text: str) -> list[str]:
    """Targets of the markdown links and images of ``text`` that point into the repository.

    >>> relative_links("[a](docs/x.md#top) ![p](img.png) [w](https://example.org) [s](#section)")
    ['docs/x.md', 'img.png']
    """
    out = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target) or target.startswith("#"):
            continue
        out.append(target.split("#", 1)[0])
    return out


def test_link_parser():
    assert relative_links("[a](docs/x.md#top) ![p](img.png) [w](https://example.org) [s](#section)") == [
        "docs/x.md", "img.png"]
    assert relative_links('[t](a/b.md "title") [m](mailto:x@y)') == ["a/b.md"]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(page):
    text = page.read_text()
    missing = [t for t in relative_links(text) if not (page.parent / t).exists()]
    assert not missing, f"{page.relative_to(ROOT)} links files that do not exist: {missing}"
    assert "/work/shared" not in text and "MMPPO_SPEC.md" not in text and "ARCHITECTURE.md" not in text


def test_docs_are_linked_from_the_readme():
    readme = relative_links((ROOT / "README.md").read_text())
    for page in PAGES[1:]:
        assert f"docs/{page.name}" in readme, f"README does not link docs/{page.name}"
