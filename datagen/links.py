"""Sharing files between datasets: hardlinks where the filesystem allows, copies otherwise."""
from __future__ import annotations

import errno
import os
import shutil
from pathlib import Path


def link_or_copy(src: Path, dst: Path) -> bool:
    """Hardlink src to dst (True) or copy it when linking is impossible (False)."""
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
        return True
    except OSError as e:
        if e.errno not in (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EACCES):
            raise
        shutil.copy2(src, dst)
        return False


def link_tree(src: Path, dst: Path) -> tuple[int, int]:
    """Mirror a folder by links; returns (linked, copied) file counts. Hidden names (stage records,
    locks, temporaries) stay behind: they describe the source folder, not the copy."""
    linked = copied = 0
    for p in sorted(Path(src).rglob("*")):
        if p.is_file() and not any(s.startswith(".") for s in p.relative_to(src).parts):
            if link_or_copy(p, Path(dst) / p.relative_to(src)):
                linked += 1
            else:
                copied += 1
    return linked, copied


def disk_usage(*roots: Path, besides: Path | None = None) -> dict:
    """Bytes under roots: `apparent` (every path counted, what copies would cost) and `actual`
    (each inode once, leaving out inodes that are also under `besides`, e.g. the source dataset)."""
    def inodes(root):
        for p in Path(root).rglob("*"):
            if p.is_file():
                st = p.stat()
                yield (st.st_dev, st.st_ino), st.st_size
    skip = {k for k, _ in inodes(besides)} if besides else set()
    seen, apparent, actual = set(), 0, 0
    for root in roots:
        for key, size in inodes(root):
            apparent += size
            if key not in seen and key not in skip:
                seen.add(key)
                actual += size
    return {"apparent": apparent, "actual": actual}


def is_inside(child: Path, parent: Path) -> bool:
    child, parent = Path(child).resolve(), Path(parent).resolve()
    return child == parent or parent in child.parents
