"""The README's and the docs' code runs as written: every ``python`` block, in order, one shared
namespace per page, in a folder holding the page's JSON blocks that name a file
(``// saved as NAME.json`` on their first line)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import clothgrad as cg

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
_BLOCK = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)
_SAVED_AS = re.compile(r"// saved as (\S+)")


def blocks(page: Path) -> list[tuple[str, str]]:
    """The fenced code blocks of a page: (language, text)."""
    return _BLOCK.findall(page.read_text(encoding="utf-8"))


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_code_blocks_run(page, tmp_path, monkeypatch):
    """Each page's Python examples run without error (JSON scenes they load included)."""
    found = blocks(page)
    for language, text in found:
        if language == "json" and (name := _SAVED_AS.match(text)):
            (tmp_path / name.group(1)).write_text(text, encoding="utf-8")
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": f"docs:{page.name}"}
    for language, text in found:
        if language == "python":
            exec(compile(text, f"{page.name}:python-block", "exec"), namespace)


def test_pages_link_only_inside_the_repository():
    """No page, docstring or message points outside the repository (a clone has no
    ``../shared``), and every relative link of the docs resolves."""
    for page in PAGES:
        text = page.read_text(encoding="utf-8")
        assert "../shared" not in text and "DESIGN.md" not in text, page
        for target in re.findall(r"\]\(([^)#:]+)(?:#[^)]*)?\)", text):
            assert (page.parent / target).exists(), f"{page.name}: broken link {target}"
    for source in (ROOT / "clothgrad").rglob("*.py"):
        text = source.read_text(encoding="utf-8")
        assert "DESIGN" not in text and "shared/" not in text, source


def test_every_scene_key_is_documented():
    """docs/scenes.md names every key the scene loader accepts."""
    from clothgrad.scene import loader

    text = (ROOT / "docs" / "scenes.md").read_text(encoding="utf-8")
    keys = (loader._TOP_KEYS + loader._CLOTH_KEYS + loader._MATERIAL_KEYS + loader._OBSTACLE_KEYS
            + loader._HANDLE_KEYS + loader._WIND_KEYS + loader._MAGIC_KEYS + loader._IGNORED_MAGIC_KEYS
            + loader.DISABLE_MODULES)
    missing = [key for key in keys if f"`{key}`" not in text and f'"{key}"' not in text]
    assert not missing, missing
    assert set(cg.scene_names()) <= set(re.findall(r"^\| `(\w+)` \|", text, re.M))
