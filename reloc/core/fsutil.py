"""Putting a finished folder in place atomically.

Writers of folders (``reloc.evaluation.report``, ``reloc.synth``) fill a hidden temporary sibling
of the target and call :func:`swap_into_place` when every file is complete, so the
target never holds half an output: it is either the old folder or the new one.
Whether the target may be replaced at all is the caller's decision, taken before.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
from pathlib import Path

__all__ = ["swap_into_place"]


def swap_into_place(tmp: Path, target: Path) -> None:
    """Rename the finished folder ``tmp`` to ``target``, replacing a folder there.

    ``tmp`` must be on the same file system as ``target`` (a sibling). An existing
    ``target`` is first renamed into a hidden ``.<name>.old-*`` folder next to
    ``tmp``, and deleted once ``tmp`` is in place; if that rename fails, the old
    folder is put back and the ``OSError`` propagates (``tmp`` is left to the caller).
    """
    if not target.exists():
        tmp.rename(target)
        return
    trash = Path(tempfile.mkdtemp(prefix=f".{target.name}.old-", dir=tmp.parent))
    target.rename(trash / "old")
    try:
        tmp.rename(target)
    except OSError:
        (trash / "old").rename(target)  # put the previous folder back
        with contextlib.suppress(OSError):
            trash.rmdir()
        raise
    shutil.rmtree(trash, ignore_errors=True)
