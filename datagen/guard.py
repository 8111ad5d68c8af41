"""What keeps outputs safe: argument rules, one writer per output folder, and stage records.

- Names, output folders and numbers are checked before anything is written (`check_name`, `check_out`,
  `int_in`, `float_in`: every number a user gives has a bound that means something).
- `output_lock(folder)` is an advisory file lock held for the whole run (released by the kernel
  on exit or crash); a second writer gets a DatagenError naming the process that holds it.
  Worker processes and Ray tasks run under their parent's lock and take none of their own.
- Stale temporary folders of killed runs are removed only by the holder of the lock
  (`clean_stale`).
- Every folder a derived stage writes gets a record beside it (`.NAME.datagen.json`: stage,
  options, input fingerprint), removed before the folder is replaced and written after it is in
  place: a folder counts as done only with a record that names the options it was made with.
- Every dataset a stage writes (a rendered scene, a variant, a perturbed copy) gets a content
  record (`.content.datagen.json`: sha256 of each file), which `datagen validate` compares, so a
  file edited in place afterwards (e.g. through a hardlink shared with another dataset) is found.
"""
from __future__ import annotations

import argparse
import fcntl
import fnmatch
import hashlib
import json
import math
import os
import re
import shutil
import sys
from contextlib import contextmanager
from pathlib import Path

from .errors import DatagenError
from .fileio import forget_record, read_record_json, write_json_atomic, write_record_json

RECORD = ".datagen.json"
LOCK = ".datagen.lock"
CONTENT = ".content.datagen.json"
# names BOP gives to its splits and folders: an output folder named so would pass for one of them
BOP_NAMES = ("train*", "test*", "val*", "models*", "camera*", "rgb", "gray", "depth*", "mask*", "scene*",
             "xyz_crop", "[0-9]*")
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]*")
_HELD: dict[str, int] = {}  # resolved lock path -> open fd (locks this process holds; re-entrant)


def check_name(value: str, option: str, reserved: tuple[str, ...] = ()) -> str:
    """A plain folder name: letters, digits, '_', '.', '-', not starting with '.' or '-', no '/'."""
    if not isinstance(value, str) or not _NAME.fullmatch(value) or value in (".", ".."):
        raise DatagenError(f"{option} '{value}': must be a plain folder name (letters, digits, '_', '.', '-'; "
                           f"no '/', not starting with '.'), e.g. rgb_inpaint")
    for r in reserved:
        if fnmatch.fnmatchcase(value, r):
            raise DatagenError(f"{option} '{value}' names an input folder of the dataset or a BOP split or "
                               f"folder ({r}); choose a new name (e.g. rgb_inpaint)")
    return value


MAX_IDS = 1_000_000  # BOP scene, image and object ids have six digits ({id:06d})
MAX_SEED = 2**32 - 1  # a 32-bit seed, as numpy's legacy seeding and most tools take


def int_in(lo: int, hi: int, note: str = ""):
    """An argparse type: an integer in lo..hi (`note` says what the bound means). argparse prints the
    flag with the message and exits 2 before anything runs."""
    def parse(s: str) -> int:
        try:
            v = int(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected an integer in {lo}..{hi}, got '{s}'") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"must be in {lo}..{hi}{note}, got {v}")
        return v
    return parse


def float_in(lo: float, hi: float, note: str = "", low_open: bool = False):
    """An argparse type: a finite number in [lo, hi] (or (lo, hi] with low_open)."""
    shown = f"{'(' if low_open else '['}{lo:g}, {hi:g}]"

    def parse(s: str) -> float:
        try:
            v = float(s)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number in {shown}, got '{s}'") from None
        if not (math.isfinite(v) and (lo < v if low_open else lo <= v) and v <= hi):
            raise argparse.ArgumentTypeError(f"must be a number in {shown}{note}, got {s}")
        return v
    return parse


def check_out(out: str | Path, option: str, inputs: tuple = (), allow_existing: bool = True) -> Path:
    """An output folder argument: not an existing file, not an input, not inside one, none inside it."""
    if not str(out).strip():  # Path('') is the current folder: an empty value is a slip, not a choice
        raise DatagenError(f"{option} '{out}': empty; give the folder to write into (e.g. {option} output/x; "
                           f"{option} . for the current folder)")
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise DatagenError(f"{option} {out}: is an existing file, not a folder; choose a folder path")
    if not allow_existing and out.exists():
        raise DatagenError(f"{option} {out}: exists; choose a new folder")
    for src in inputs:
        src = Path(src)
        r_out, r_src = out.resolve(), src.resolve()
        if r_out == r_src or r_src in r_out.parents:
            raise DatagenError(f"{option} {out}: is inside the input {src}, which is never written; choose a "
                               f"folder outside it")
        if r_out in r_src.parents:
            raise DatagenError(f"{option} {out}: contains the input {src}; choose a folder beside it, not above it")
    return out


def check_own_files(folder: Path, names: list[str], command: str, option: str = "--out") -> None:
    """A command that writes files of fixed names into a folder of the user's choice replaces only the
    files it wrote there itself, unchanged since (sha256 in the folder's `.<command>.datagen.json`): a
    user's file of the same name is named and kept, before anything is written."""
    folder = Path(folder)
    rec_path = folder / f".{command}{RECORD}"
    try:
        mine = json.loads(rec_path.read_text()).get("files", {})
    except (OSError, ValueError, AttributeError):
        mine = {}
    theirs = [n for n in names if (folder / n).exists()
              and not ((folder / n).is_file() and mine.get(n) == file_digest(folder / n))]
    if theirs:
        raise DatagenError(f"{option} {folder}: holds {', '.join(theirs[:4])}{' ...' if len(theirs) > 4 else ''} "
                           f"({len(theirs)} file(s)) that `datagen {command}` did not write (or that changed since), "
                           f"and would replace; choose a new or empty folder, or move them")


def record_own_files(folder: Path, names: list[str], command: str) -> None:
    """What `check_own_files` lets a rerun replace: the digests of the files just written."""
    folder = Path(folder)
    write_json_atomic(folder / f".{command}{RECORD}",
                      {"command": command, "files": {n: file_digest(folder / n) for n in names if (folder / n).is_file()}})


def _holder(path: Path) -> str:
    try:
        return path.read_text().strip() or "another process"
    except OSError:
        return "another process"


@contextmanager
def output_lock(folder: str | Path, lock_file: str | Path | None = None):
    """Hold the advisory lock of an output folder for the duration of the block (re-entrant).

    The lock file is removed on release (while still locked), so outputs carry no lock files; a
    process that locked a file just removed that way sees that it is no longer at `path`, and retries.
    """
    folder = Path(folder)
    path = Path(lock_file) if lock_file else folder / LOCK
    key = str(path.resolve())
    if key in _HELD:
        yield
        return
    created = [p for p in (path.parent, *path.parent.parents) if not p.exists()]
    tries = 0
    while True:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
        except FileNotFoundError as e:  # removed by a writer that just finished and left it empty: again
            tries += 1
            if tries < 50:
                continue
            raise DatagenError(f"{path.parent}: output directory is not writable ({e.strerror}); choose another "
                               f"--out") from None
        except OSError as e:
            raise DatagenError(f"{path.parent}: output directory is not writable ({e.strerror}); choose another "
                               f"--out") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise DatagenError(f"{folder}: is being written by {_holder(path)} (lock {path}); wait for it to "
                               f"finish or stop it, then rerun") from None
        try:
            same = os.stat(path).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)
    try:
        os.ftruncate(fd, 0)
        os.write(fd, f"process {os.getpid()} ({' '.join(sys.argv[:3])})\n".encode())
    except OSError:
        pass
    _HELD[key] = fd
    try:
        yield
    finally:
        _HELD.pop(key, None)
        try:
            os.unlink(path)
        except OSError:
            pass
        os.close(fd)  # releases the lock
        for p in created:  # a refused or empty run leaves no folder behind (only empty ones are removed)
            try:
                p.rmdir()
            except OSError:
                break


def check_idle(folder: str | Path, option: str = "dataset") -> None:
    """A reader's check that no writer holds the folder's lock (`datagen render` adding scenes, masks,
    inpaint): scenes appear whole, but a listing taken mid-render is of a dataset that is not done. The
    lock is tested, not taken, so any number of readers share a dataset."""
    path = Path(folder) / LOCK
    if holds_lock(folder) or not path.is_file():
        return
    if _locked(path):
        raise DatagenError(f"{option} {folder}: is being written by {_holder(path)} (lock {path}); wait for it to "
                           f"finish, then rerun")


def _locked(path: Path) -> bool:
    """Whether some process holds a flock on `path`: read from /proc/locks where there is one (a test that
    takes no lock, so a writer starting this instant never finds it taken), else by trying a shared lock."""
    try:
        st = os.stat(path)
    except OSError:
        return False  # released and removed since
    try:
        with open("/proc/locks") as f:
            ours = f"{os.major(st.st_dev):02x}:{os.minor(st.st_dev):02x}:{st.st_ino}"
            return any(len(p) > 5 and p[1] == "FLOCK" and p[5].lower() == ours
                       for p in (line.split() for line in f))
    except OSError:
        pass
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return False
    try:
        fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
        return False
    except BlockingIOError:
        return True
    finally:
        os.close(fd)


def holds_lock(folder: str | Path, lock_file: str | Path | None = None) -> bool:
    return str(Path(lock_file or Path(folder) / LOCK).resolve()) in _HELD


def clean_stale(root: Path, patterns: tuple[str, ...], lock_file: Path | None = None) -> list[Path]:
    """Remove temporary leftovers of killed runs (glob patterns relative to `root`); only by the
    holder of root's lock (or `lock_file`), so no other writer can be using them."""
    if not holds_lock(root, lock_file):
        raise RuntimeError(f"clean_stale({root}) without holding its lock")
    removed = []
    for pat in patterns:
        for p in Path(root).glob(pat):
            if p.is_dir() and not p.is_symlink():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            removed.append(p)
    return removed


def fingerprint(*paths: Path, part=None) -> str:
    """Identity of input files (name, size, mtime), cheap enough to check on every rerun. Folders are
    walked; hidden names (records, locks, temporaries) are skipped; a missing path counts as such.
    `part` (default `fingerprint_part`) gives each path's share: a dataset handle passes its cached one."""
    h = hashlib.sha256()
    for p in paths:
        h.update((part or fingerprint_part)(Path(p)))
    return h.hexdigest()[:20]


def fingerprint_part(p: Path) -> bytes:
    """What one path adds to a fingerprint: its name, then each file's relative path, size and mtime."""
    if p.is_dir():
        files = sorted(q.relative_to(p) for q in p.rglob("*") if q.is_file()
                       and not any(s.startswith(".") for s in q.relative_to(p).parts))
    else:
        files = [Path()]
    out = [f"[{p.name}]\n"]
    for rel in files:
        try:
            st = (p / rel).stat()
            out.append(f"{rel}|{st.st_size}|{st.st_mtime_ns}\n")
        except FileNotFoundError:
            out.append(f"{rel}|missing\n")
    return "".join(out).encode()


def record_path(folder: Path) -> Path:
    """A folder's record lies beside it (`.NAME.datagen.json`), so image folders hold only images."""
    folder = Path(folder)
    return folder.parent / f".{folder.name}{RECORD}"


def read_record(folder: Path) -> dict | None:
    """A folder's record, or None (none, or unreadable); read once while unchanged (`read_record_json`)."""
    try:
        return read_record_json(record_path(folder))
    except (OSError, ValueError, DatagenError):
        return None


def publish_dir(tmp: Path, final: Path, record: dict) -> None:
    """Move a finished folder into place with its record. The old record goes first and the new one
    comes last, so a folder without a record (an interrupted move) counts as not done; the record
    holds the folder's own fingerprint, so a folder changed or removed since counts as not done too."""
    record_path(final).unlink(missing_ok=True)
    forget_record(record_path(final))
    replace_dir(tmp, final)
    write_record_json(record_path(final), {**record, "output": fingerprint(final)})


def current_record(folder: Path, stage: str, options: dict, inputs: str | None = None) -> dict | None:
    """The folder's record when the folder is this stage's output, made with `options` (and these inputs),
    unchanged since; None otherwise. A caller that also needs what the record says reads it once."""
    r = read_record(folder)
    ok = (r is not None and r.get("stage") == stage and r.get("options") == options
          and (inputs is None or r.get("inputs") == inputs) and Path(folder).is_dir()
          and r.get("output") == fingerprint(folder))
    return r if ok else None


def is_current(folder: Path, stage: str, options: dict, inputs: str | None = None) -> bool:
    """The folder is this stage's output, made with `options` (and these inputs), unchanged since."""
    return current_record(folder, stage, options, inputs) is not None


def replace_dir(tmp: Path, final: Path) -> None:
    """Move a finished temporary folder into place; the folder it replaces (checked by the caller to
    be this stage's own earlier output) is moved aside first and removed after."""
    old = None
    if final.exists():
        old = final.parent / f".{final.name}.old_{os.getpid()}"
        os.rename(final, old)
    os.rename(tmp, final)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def options_diff(old: dict, new: dict, prefix: str = "") -> str:
    """The options that differ, nested ones by their dotted path (`inpaint.backend: 'fsr' -> 'telea'`)."""
    parts = []
    for k in sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k)):
        a, b = old.get(k), new.get(k)
        parts.append(options_diff(a, b, f"{prefix}{k}.") if isinstance(a, dict) and isinstance(b, dict)
                     else f"{prefix}{k}: {a!r} -> {b!r}")
    return ", ".join(parts) or "none"


_DIGESTS: dict[tuple, str] = {}  # (device, inode, size, mtime): sha256, so files linked N times are read once


def file_digest(path: Path) -> str:
    st = os.stat(path)
    key = (st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns)  # not ctime: each new link changes it
    if key not in _DIGESTS:
        with open(path, "rb") as f:
            _DIGESTS[key] = hashlib.file_digest(f, "sha256").hexdigest()
    return _DIGESTS[key]


def file_digests(root: Path) -> dict[str, str]:
    """sha256 of every file under root by relative path (hidden names, i.e. records, left out)."""
    root = Path(root)
    return {p.relative_to(root).as_posix(): file_digest(p) for p in sorted(root.rglob("*"))
            if p.is_file() and not any(s.startswith(".") for s in p.relative_to(root).parts)}


def write_content_record(root: Path, stage: str) -> None:
    """Record what `stage` wrote under root, for `content_changes` (and `datagen validate`) to compare."""
    write_json_atomic(Path(root) / CONTENT, {"stage": stage, "files": file_digests(root)})


def content_changes(root: Path) -> list[tuple[Path, str]]:
    """(file, problem) for every file whose content differs from root's content record (none without one)."""
    rec_path = Path(root) / CONTENT
    try:
        rec = json.loads(rec_path.read_text())
        files, stage = dict(rec["files"]), rec.get("stage", "datagen")
    except FileNotFoundError:
        return []
    except (OSError, ValueError, KeyError, TypeError):
        return [(rec_path, "unreadable content record; delete it to stop checking content")]
    out = []
    for rel, digest in files.items():
        p = Path(root) / rel
        if not p.is_file():
            out.append((p, f"missing, but `datagen {stage}` wrote it ({rec_path.name})"))
            continue
        with open(p, "rb") as f:  # read again, not from the cache: an edit may keep size and times
            if hashlib.file_digest(f, "sha256").hexdigest() != digest:
                out.append((p, f"content differs from what `datagen {stage}` wrote (sha256 in {rec_path}): it was "
                               f"changed in place, perhaps through a hardlink another dataset shares; rebuild it "
                               f"(docs/validate-and-reruns.md: 'Editing a dataset')"))
    return out
