"""reloc.core.fsutil.swap_into_place: the target is always either the old or the new folder."""

from __future__ import annotations

from pathlib import Path

import pytest

from reloc.core.fsutil import swap_into_place


def _folder(path: Path, **files: str) -> Path:
    path.mkdir()
    for name, text in files.items():
        (path / name).write_text(text)
    return path


def _contents(path: Path) -> dict[str, str]:
    return {p.name: p.read_text() for p in path.iterdir()}


def test_new_target(tmp_path):
    tmp = _folder(tmp_path / ".out.partial", a="new")
    swap_into_place(tmp, tmp_path / "out")
    assert _contents(tmp_path / "out") == {"a": "new"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]


def test_replaces_an_existing_folder(tmp_path):
    _folder(tmp_path / "out", a="old", b="old only")
    tmp = _folder(tmp_path / ".out.partial", a="new")
    swap_into_place(tmp, tmp_path / "out")
    assert _contents(tmp_path / "out") == {"a": "new"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no trash left


def test_failed_rename_puts_the_old_folder_back(tmp_path, monkeypatch):
    target = _folder(tmp_path / "out", a="old")
    tmp = _folder(tmp_path / ".out.partial", a="new")
    real_rename = Path.rename

    def rename(self, dest):
        if self == tmp:
            raise OSError(28, "No space left on device")
        return real_rename(self, dest)

    monkeypatch.setattr(Path, "rename", rename)
    with pytest.raises(OSError, match="No space"):
        swap_into_place(tmp, target)
    assert _contents(target) == {"a": "old"}
    assert sorted(p.name for p in tmp_path.iterdir()) == [".out.partial", "out"]
