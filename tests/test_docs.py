"""The documentation holds together: the README stays short and shows its picture, the model card
stays short, every relative link reaches a file (and a heading, for ``#anchor`` links), and each
figure has one home (the network-alone score lives in the model card and docs/benchmarks.md only)."""
from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.conftest import REPO

README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
PAGES = [README, *DOCS]

#: [text](target) and ![alt](target); the target ends at the first space or closing parenthesis.
LINK = re.compile(r"!?\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")
IMAGE = re.compile(r"!\[(?:[^\]\\]|\\.)*\]\(\s*<?([^)\s>]+)")
HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*#*\s*$")
#: The network-alone Scene Flow 3 px error: its homes are the model card and the benchmarks page.
NETWORK_ALONE_FIGURE = "45.8"
FIGURE_HOMES = {"model-card.md", "benchmarks.md"}


def outside_fences(text: str) -> list[str]:
    """The lines of ``text`` outside fenced code blocks (``` or ~~~)."""
    lines, fence = [], None
    for line in text.splitlines():
        stripped = line.lstrip()
        if fence is None and stripped[:3] in ("```", "~~~"):
            fence = stripped[:3]
        elif fence is not None:
            if stripped.startswith(fence):
                fence = None
        else:
            lines.append(line)
    return lines


def prose_lines(text: str) -> list[str]:
    """The lines outside fenced code blocks, with inline code spans blanked out."""
    return [re.sub(r"`[^`]*`", "``", line) for line in outside_fences(text)]


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: markup dropped, lower case, punctuation other than
    hyphens and underscores removed, each space a hyphen."""
    text = re.sub(r"!?\[([^\]]*)\]\([^)]*\)", r"\1", heading)   # links keep their text
    text = re.sub(r"<[^>]+>", "", text).replace("`", "")
    text = text.strip().lower()
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def anchors(page: Path) -> set[str]:
    """Every heading anchor of ``page``, with GitHub's -1, -2, ... for repeated headings."""
    seen: dict[str, int] = {}
    found = set()
    for line in outside_fences(page.read_text(encoding="utf-8")):
        m = HEADING.match(line)
        if not m:
            continue
        slug = github_slug(m.group(2))
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        found.add(slug if n == 0 else f"{slug}-{n}")
    return found


def relative_links(page: Path) -> list[str]:
    links = []
    for line in prose_lines(page.read_text(encoding="utf-8")):
        for target in LINK.findall(line):
            if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:, ...
                continue
            links.append(target)
    return links


def test_github_slug_follows_githubs_rules():
    assert github_slug("Moving scenes: `--deform`, `--instrument-motion`") == "moving-scenes---deform---instrument-motion"
    assert github_slug("`endostereo reconstruct` and `endostereo rectify`") == "endostereo-reconstruct-and-endostereo-rectify"
    assert github_slug("Training pairs: `SyntheticStereoDataset`") == "training-pairs-syntheticstereodataset"
    assert github_slug("VIDEO_DIR") == "video_dir"
    assert github_slug("At 1280 x 1024") == "at-1280-x-1024"


def test_readme_is_at_most_100_lines():
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 100, f"README.md has {len(lines)} lines; the limit is 100"


def test_readme_shows_a_picture_that_exists():
    pictures = [t for line in prose_lines(README.read_text(encoding="utf-8")) for t in IMAGE.findall(line)]
    assert pictures, "README.md shows no picture"
    for target in pictures:
        path = (README.parent / target.split("#")[0]).resolve()
        assert path.is_file(), f"README.md shows {target}, which does not exist"
        assert path.stat().st_size < 400 * 1024, f"{target} is {path.stat().st_size} bytes; keep it under 400 KB"


def test_model_card_is_at_most_150_lines():
    lines = (REPO / "docs" / "model-card.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 150, f"docs/model-card.md has {len(lines)} lines; the limit is 150"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(REPO)))
def test_relative_links_reach_a_file_and_a_heading(page):
    broken = []
    for target in relative_links(page):
        path_part, _, anchor = target.partition("#")
        path = (page.parent / path_part).resolve() if path_part else page
        if not path.exists():
            broken.append(f"{target}: no such file")
            continue
        if anchor and path.suffix == ".md" and anchor.lower() not in anchors(path):
            broken.append(f"{target}: no heading #{anchor} in {path.relative_to(REPO)}")
    assert not broken, f"{page.relative_to(REPO)}: " + "; ".join(broken)


def test_network_alone_figure_has_one_home():
    repeats = [str(p.relative_to(REPO)) for p in PAGES
               if p.name not in FIGURE_HOMES and NETWORK_ALONE_FIGURE in p.read_text(encoding="utf-8")]
    assert not repeats, (f"{', '.join(repeats)} repeat the network-alone figure {NETWORK_ALONE_FIGURE}; "
                         "link to docs/model-card.md or docs/benchmarks.md instead")
