"""Every Python block of README.md and docs/*.md runs as written, on a fresh `tiny` dataset and map
(linked as out/tiny and out/tiny_map in a scratch folder, the paths the blocks use)."""

from __future__ import annotations

import contextlib
import io
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]
BLOCK = re.compile(r"^```python\n(.*?)^```", re.S | re.M)


def _blocks(page: Path) -> list[str]:
    return BLOCK.findall(page.read_text())


def test_the_pages_with_python_blocks_are_found():
    with_code = [p.name for p in PAGES if _blocks(p)]
    assert "README.md" in with_code and "plugins.md" in with_code


@pytest.mark.parametrize("page", [p for p in PAGES if _blocks(p)], ids=lambda p: str(p.relative_to(ROOT)))
def test_python_blocks_run(page, tiny_dataset, tiny_map, tmp_path, monkeypatch):
    (tmp_path / "out").mkdir()
    (tmp_path / "out" / "tiny").symlink_to(tiny_dataset)
    (tmp_path / "out" / "tiny_map").symlink_to(tiny_map)
    monkeypatch.chdir(tmp_path)
    namespace: dict = {"__name__": "__docs__"}
    printed = io.StringIO()
    for i, code in enumerate(_blocks(page)):
        with contextlib.redirect_stdout(printed):
            exec(compile(code, f"{page.name}, python block {i + 1}", "exec"), namespace)
    out = printed.getvalue()
    print(out)
    assert out.strip(), "the blocks print what they found"
    if page.name == "README.md":
        assert "| rank | db image | inliers | error | selected |" in out and "yes" in out
        assert namespace["result"].localized and namespace["mine"].localized
        assert namespace["mine"].candidates[0].error != namespace["result"].candidates[0].error
    if page.name == "plugins.md":
        assert "2 of 2 localized" in out
