"""Output files get the permissions the user's umask asks for.

Files written atomically (a ``tempfile.mkstemp`` file renamed into place) are created mode 0600
whatever the umask, so results shared in a group folder or served to a viewer are unreadable to
others. :func:`honour_umask` gives files ``0666 & ~umask`` and folders ``0777 & ~umask``, as
``open()`` and ``mkdir`` would; the workflow applies it to every stage's outputs.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterable


def current_umask() -> int:
    """The process umask (read by setting and restoring it: there is no getter)."""
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def default_mode(directory: bool = False) -> int:
    """The mode a new file (or folder) would get from ``open()`` (``mkdir``) under the umask."""
    return (0o777 if directory else 0o666) & ~current_umask()


def honour_umask(paths: Iterable[str | os.PathLike]) -> list[Path]:
    """Set ``paths`` (folders walked, symlinks left alone) to :func:`default_mode`; missing
    paths are skipped. Returns the paths changed."""
    file_mode, dir_mode = default_mode(False), default_mode(True)
    changed = []
    for p in paths:
        p = Path(p)
        if p.is_symlink() or not p.exists():
            continue
        items = [p] + (sorted(p.rglob("*")) if p.is_dir() else [])
        for item in items:
            if item.is_symlink():
                continue
            mode = dir_mode if item.is_dir() else file_mode
            if (item.stat().st_mode & 0o777) != mode:
                os.chmod(item, mode)
                changed.append(item)
    return changed
