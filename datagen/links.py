"""Sharing files between datasets without letting an edit of one change the other.

A shared file is a hardlink (one inode, two names), so writing into it in place would change
both datasets at once. Every file shared here is therefore made read-only (the inode's write bits
cleared, so both names refuse an in-place write; atomic writes, which replace a name, still work),
and where that cannot be done (a file owned by someone else) it is copied instead. Copies are made
where linking is impossible (another filesystem, no hardlinks).
"""
from __future__ import annotations

import errno
import os
import shutil
import stat
from pathlib import Path

# errors of the filesystem being written (its space, quota, mount): named by the output file
WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EFBIG}
_NO_LINK = (errno.EXDEV, errno.EPERM, errno.EMLINK, errno.ENOTSUP, errno.EACCES)


def _named_by(e: OSError, dst: Path) -> OSError:
    """The error naming the output file when the output's filesystem failed (a full disk), as is."""
    return OSError(e.errno, e.strerror, str(dst)) if e.errno in WRITE_ERRNOS else e


def _read_only(path: Path) -> bool:
    """Clear the write bits of path's inode (every hardlink to it); False when not allowed."""
    try:
        mode = os.stat(path).st_mode
        if mode & 0o222:
            os.chmod(path, stat.S_IMODE(mode) & ~0o222)
        return True
    except PermissionError:
        return False


def is_shared_writable(path: Path) -> bool:
    """A hardlinked file that can still be written in place (what link_or_copy never leaves)."""
    st = os.stat(path)
    return st.st_nlink > 1 and bool(st.st_mode & 0o222)


def link_or_copy(src: Path, dst: Path) -> bool:
    """Hardlink src to dst, read-only (True), or copy it where a read-only link is impossible (False)."""
    dst = Path(dst)
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.link(src, dst)
        if _read_only(dst):
            return True
        dst.unlink()
    except OSError as e:
        if e.errno not in _NO_LINK:
            raise _named_by(e, dst) from None
    try:
        shutil.copy2(src, dst)
    except OSError as e:
        dst.unlink(missing_ok=True)  # never a half-written copy
        raise _named_by(e, dst) from None
    return False


def link_tree(src: Path, dst: Path, skip=None) -> tuple[int, int]:
    """Mirror a folder by links; returns (linked, copied) file counts. Hidden names (stage records,
    locks, temporaries) stay behind: they describe the source folder, not the copy; so do the files
    whose relative path `skip` accepts."""
    linked = copied = 0
    for p in sorted(Path(src).rglob("*")):
        rel = p.relative_to(src)
        if p.is_file() and not any(s.startswith(".") for s in rel.parts) and not (skip and skip(rel)):
            if link_or_copy(p, Path(dst) / rel):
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
