"""The docs stand on their own: a short README, links that resolve, no outside references."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = ROOT / "docs"
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
TEXT_SUFFIXES = {".py", ".md", ".toml", ".sh", ".js", ".html", ".css", ".ini", ".mako", ".c"}


def _tracked_text_files() -> list[Path]:
    out = subprocess.run(
        ["git", "ls-files", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    files = [ROOT / p for p in out]
    return [p for p in files if p.suffix in TEXT_SUFFIXES and p.is_file()]


def _markdown_files() -> list[Path]:
    return [README, *sorted(DOCS.glob("*.md"))]


def _anchors(path: Path) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to hyphens."""
    anchors = set()
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            title = line.lstrip("#").strip().lower()
            title = re.sub(r"[^\w\- ]", "", title)
            anchors.add(title.replace(" ", "-"))
    anchors.update(re.findall(r'<a id="([^"]+)"', path.read_text(encoding="utf-8")))
    return anchors


def test_readme_is_a_short_user_guide() -> None:
    lines = README.read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 250, f"README.md has {len(lines)} lines; move detail into docs/"
    text = "\n".join(lines)
    for command in ("make serve", "make test", "disco analyze", "disco study validate"):
        assert command in text, command


def test_readme_maps_every_docs_page() -> None:
    text = README.read_text(encoding="utf-8")
    for page in sorted(DOCS.glob("*.md")):
        assert f"docs/{page.name}" in text, f"README's map of docs/ misses {page.name}"


@pytest.mark.parametrize("page", _markdown_files(), ids=lambda p: p.name)
def test_links_resolve(page: Path) -> None:
    for target in LINK.findall(page.read_text(encoding="utf-8")):
        if re.match(r"^[a-z]+://", target) or target.startswith("mailto:"):
            continue
        path_part, _, anchor = target.partition("#")
        dest = (page.parent / path_part).resolve() if path_part else page
        assert dest.exists(), f"{page.name}: link to missing {target}"
        assert ROOT in dest.parents or dest == ROOT, f"{page.name}: {target} leaves the repository"
        if anchor and dest.suffix == ".md":
            assert anchor in _anchors(dest), f"{page.name}: no heading for #{anchor} in {dest.name}"


def test_nothing_refers_outside_the_repository() -> None:
    """The design reference and the shared folder are not part of the product."""
    bad = re.compile(r"DESIGN\.md|DESIGN §|DESIGN section|\.\./shared/(?!paper)")
    offenders = []
    for path in _tracked_text_files():
        if path == Path(__file__).resolve():
            continue
        for i, line in enumerate(path.read_text(encoding="utf-8", errors="replace").splitlines()):
            if bad.search(line):
                offenders.append(f"{path.relative_to(ROOT)}:{i + 1}: {line.strip()[:80]}")
    assert not offenders, "\n".join(offenders)


CODE_PATH = re.compile(
    r"`((?:sim|policies|study|app|analysis|core|scripts|migrations|examples|tests)/[\w./-]+)`"
)


@pytest.mark.parametrize("page", _markdown_files(), ids=lambda p: p.name)
def test_named_files_exist(page: Path) -> None:
    """Every repository path a page names in code quotes is there (placeholders in capitals)."""
    for name in CODE_PATH.findall(page.read_text(encoding="utf-8")):
        if any(part.isupper() for part in re.split(r"[-./]", name)):
            continue  # a pattern such as policies/checkpoints/TASK-diffusion.pt
        assert (ROOT / name).exists(), f"{page.name} names {name}, which does not exist"


def test_every_setting_is_in_the_experimenters_table() -> None:
    """Each ``DISCO_*`` variable (a field of core/settings.py) has its row in the table."""
    from core.settings import Settings, env_name

    text = (DOCS / "experimenter.md").read_text(encoding="utf-8")
    rows = set(re.findall(r"^\s*\| `(DISCO_[A-Z_]+)` \|", text, re.MULTILINE))
    assert rows == {env_name(field) for field in Settings.model_fields}
