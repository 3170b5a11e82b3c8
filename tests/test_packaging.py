"""pyproject.toml lists the packages explicitly: every package folder must be in the list,
or a normal (non-editable) install silently leaves it out."""

from __future__ import annotations

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_listed_in_pyproject():
    tomllib = pytest.importorskip("tomllib")  # Python >= 3.11
    conf = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["tool"]
    listed = set(conf["setuptools"]["packages"])
    package_dir = conf["setuptools"]["package-dir"]  # {"reloc": "reloc", "reloc.cli": "cli"}
    found = set()
    for top, folder in package_dir.items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            found.add(".".join((top, *rel.parts)))
    assert "reloc.synth" in found
    assert found == listed
