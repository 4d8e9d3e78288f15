"""The documentation: every link resolves, the CAN tables are the DBC's, the README stays a hub."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tiwm.io.can import doc

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", ROOT / "CHANGELOG.md", *sorted((ROOT / "docs").glob("*.md"))]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def _anchors(markdown: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    out = set()
    for heading in re.findall(r"(?m)^#+ (.+)$", markdown):
        out.add(re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-"))
    return out


@pytest.mark.parametrize("page", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_resolves(page):
    text = page.read_text()
    for target in LINK.findall(text):
        if target.startswith(("http://", "https://", "mailto:")):
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        assert dest.exists(), f"{page.name}: {target} does not exist"
        assert ROOT in dest.parents or dest == ROOT, f"{page.name}: {target} points outside the repository"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest.read_text()), f"{page.name}: {target}: no heading for #{anchor}"


def test_the_can_document_is_generated_from_the_dbc():
    text = (ROOT / "docs" / "can.md").read_text()
    assert doc.rewrite(text) == text, "docs/can.md is stale: run python -m tiwm.io.can.doc docs/can.md"
    for message in ("TIWM_CONTROL_TARGET", "TIWM_HEARTBEAT_CONFIG", "TIWM_FD_PLAN_POINTS"):
        assert f"| {message} |" in text


def test_the_readme_is_a_hub():
    text = (ROOT / "README.md").read_text()
    assert len(text) <= 12_000, len(text)
    section = text.split("## Quick start", 1)[1].split("\n## ", 1)[0]
    assert section.count("```") == 2  # one block, with exactly the two commands
    quick = section.split("```")[1].removeprefix("bash")
    assert [line.split()[0] for line in quick.strip().splitlines()] == ["scripts/demo", "scripts/test"]
    for page in (
        "docs/architecture.md",
        "docs/can.md",
        "docs/int8.md",
        "docs/benchmark.md",
        "docs/reliability.md",
        "docs/demo-model.md",
        "docs/scene-schema.md",
        "docs/safety.md",
        "docs/cli.md",
        "docs/closed-loop.md",
        "docs/ros2.md",
        "docs/deploy.md",
        "docs/view.md",
    ):
        assert f"]({page})" in text, page


def test_no_document_points_at_the_shared_folder():
    for page in DOCS:
        assert "../shared" not in page.read_text(), page
