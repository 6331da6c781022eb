"""The user documentation: links that resolve inside the repository, no development
history, and an API reference that builds without warnings."""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = sorted([ROOT / "README.md", ROOT / "CHANGELOG.md", ROOT / "russ_sim/perception/weights/MODEL_CARD.md",
                *(ROOT / "docs").rglob("*.md")])
# Notes of the project's authors that are not part of the repository.
OUTSIDE = ("DESIGN.md", "PAPER.md", "FACTS.md", "STYLE.md")
LINK = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)|<img[^>]*\bsrc=\"([^\"]+)\"")
HISTORY = re.compile(r"session [0-9]|last session|this session", re.I)


def links(text: str) -> list[str]:
    """Markdown link and image targets and <img src> of a page, code spans and blocks left out."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)
    return [a or b for a, b in LINK.findall(text)]


def anchors(text: str) -> set[str]:
    """GitHub's heading anchors of a page: lower case, punctuation dropped, spaces as hyphens."""
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    out = set()
    for heading in re.findall(r"^#{1,6}\s+(.+?)\s*$", text, flags=re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.lower()).replace(" ", "-")
        out.add(slug)
    return out


def relative(target: str) -> bool:
    return not re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I) and not target.startswith("#")


def test_link_parser_finds_links_images_and_skips_code():
    text = "[a](docs/x.md#y) ![b](fig.png \"t\") `[c](no.md)` <img src=\"i.png\">\n```\n[d](no2.md)\n```"
    assert links(text) == ["docs/x.md#y", "fig.png", "i.png"]
    assert not relative("https://example.org") and not relative("#anchor") and relative("../x.md")
    assert anchors("# The sensors in a second process (`server.py`)\n## Eq. 4–5, the paper's") == {
        "the-sensors-in-a-second-process-serverpy", "eq-45-the-papers"}


def test_every_page_exists():
    for name in ("README.md", "CHANGELOG.md", "docs/architecture.md", "docs/paper.md", "docs/troubleshooting.md"):
        assert (ROOT / name).is_file(), name


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve_inside_the_repository(page):
    text = page.read_text(encoding="utf-8")
    bad = []
    for target in filter(relative, links(text)):
        path = target.split("#", 1)[0]
        if not path:
            continue
        dest = (page.parent / path).resolve()
        if not dest.is_relative_to(ROOT):
            bad.append(f"{target}: leaves the repository")
        elif not dest.exists():
            bad.append(f"{target}: no such file")
        elif "#" in target and dest.suffix == ".md" and target.split("#", 1)[1] not in anchors(dest.read_text("utf-8")):
            bad.append(f"{target}: no such heading")
    named = [n for n in OUTSIDE if n in text]
    assert not bad and not named, (bad, f"names files outside the repository: {named}")


def test_readme_is_short_and_starts_with_a_running_env():
    lines = (ROOT / "README.md").read_text(encoding="utf-8").splitlines()
    assert len(lines) <= 200, len(lines)
    first_screen = "\n".join(lines[:60])
    assert 'gym.make("russ_sim/MotionAwareScan-v0"' in first_screen and "env.reset(seed=" in first_screen
    assert "bash scripts/run.sh" in first_screen and "bash scripts/test.sh" in first_screen


def test_readme_quick_start_runs_an_env_step():
    """The README's first Python block, as a newcomer pastes it."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    block = re.findall(r"```python\n(.*?)```", text, flags=re.S)[0]
    assert "gym.make(" in block and "env.step(" in block
    scope: dict = {}
    exec(compile(block, "README.md", "exec"), scope)
    assert scope["obs"]["bmode"].shape == (550, 375) and scope["obs"]["time"][0] > 0
    assert {"phantom_pose", "contact_force", "protective_stop"} <= set(scope["info"])


def test_no_development_history_in_docs_and_code():
    hits = []
    for top in ("README.md", "docs", "russ_sim", "scripts"):
        base = ROOT / top
        for f in [base] if base.is_file() else base.rglob("*"):
            if not f.is_file() or "__pycache__" in f.parts:
                continue
            text = f.read_bytes().decode("utf-8", errors="ignore")
            for k, line in enumerate(text.splitlines(), 1):
                if HISTORY.search(line):
                    hits.append(f"{f.relative_to(ROOT)}:{k}: {line.strip()[:100]}")
    assert not hits, "\n".join(hits)


def test_api_reference_builds_without_warnings(tmp_path):
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    res = subprocess.run([sys.executable, str(ROOT / "scripts/build_api_docs.py"), "--out", str(tmp_path)],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr
    out = res.stdout + res.stderr
    assert ", 0 warning(s)" in res.stdout and "warn" not in res.stderr.lower(), out
    for page in ("russ_sim.html", "russ_sim/episode.html", "russ_sim/envs.html", "russ_sim/control.html"):
        assert (tmp_path / page).is_file(), page
    assert "run_episode" in (tmp_path / "russ_sim/episode.html").read_text(encoding="utf-8")
