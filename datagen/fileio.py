"""Atomic file writing and JSON helpers shared by every stage.

Everything datagen writes goes through a temporary file that is renamed into place, so an
interrupted run never leaves a file that looks complete but is truncated.
"""
from __future__ import annotations

import contextlib
import copy
import json
import os
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from .errors import DatagenError


_UMASK = os.umask(0)
os.umask(_UMASK)


def _tmp_path(path: Path) -> Path:
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    return Path(tmp)


def write_bytes_atomic(path: str | os.PathLike, data: bytes) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _tmp_path(path)
    if _RECORDS:  # a record this process rewrites is read again (nothing to do for images, or outside a scope)
        _RECORDS.pop(os.path.abspath(path), None)
    try:
        with open(tmp, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o666 & ~_UMASK)  # mkstemp creates 0600; datasets are shared files
        os.replace(tmp, path)
    except OSError as e:
        tmp.unlink(missing_ok=True)
        if e.filename is None:  # a failed write names no file: name the one being written
            raise OSError(e.errno, e.strerror, str(path)) from None
        raise
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def _json_default(o: Any):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def dumps_json(obj: Any, indent: int | None = 2) -> str:
    return json.dumps(obj, indent=indent, default=_json_default, sort_keys=False)


def write_json_atomic(path: str | os.PathLike, obj: Any, indent: int | None = 2) -> None:
    write_bytes_atomic(path, (dumps_json(obj, indent) + "\n").encode())


# A BOP label file of 1000 images with 50 instances each is about 10 MB; a JSON file 25x that is no
# label file, and parsing it would take minutes and gigabytes before saying so.
JSON_MAX_BYTES = 256 << 20


def check_size(path: str | os.PathLike, max_bytes: int, what: str) -> None:
    """Refuse a file larger than any real `what` before it is parsed (a missing file is left to the
    caller's own message)."""
    try:
        size = os.stat(path).st_size
    except OSError:
        return
    if size > max_bytes:
        raise DatagenError(f"{path}: {size / 2**20:.1f} MiB, larger than any {what} datagen reads (at most "
                           f"{max_bytes / 2**20:.0f} MiB); check that this is the right file, or split it")


def read_json(path: str | os.PathLike, what: str = "", max_bytes: int = JSON_MAX_BYTES) -> Any:
    """A JSON file, or a DatagenError naming it (`what`: the option it came from, for the message)."""
    path = Path(path)
    if not path.is_file():
        raise DatagenError(f"{path}: {what + ' ' if what else ''}file not found")
    check_size(path, max_bytes, f"{what} file" if what else "JSON file")
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise DatagenError(f"{path}: invalid JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DatagenError(f"{path}: unreadable ({e})") from None


# Stage records (masks.json, inpaint.json, a folder's .NAME.datagen.json) are consulted by every step of a
# command that resumes or checks a stage (variants: the plan, the folder checks, masks, inpainting), and
# rewritten as the stage goes. Within one command (`record_scope`) each is parsed once while it stays the
# same file: {abspath: (stamp, body)}; outside one, every read goes to disk.
_RECORDS: dict[str, tuple[tuple, Any]] = {}
_SCOPES = [0]


@contextlib.contextmanager
def record_scope():
    """One command's span (re-entrant): records read or written in it are kept for its later steps and
    forgotten when the outermost scope ends, so a later command (or a test that edits a record) reads anew."""
    _SCOPES[0] += 1
    try:
        yield
    finally:
        _SCOPES[0] -= 1
        if not _SCOPES[0]:
            _RECORDS.clear()


def _stamp(path: str | os.PathLike) -> tuple:
    st = os.stat(path)
    return st.st_dev, st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns


def read_record_json(path: str | os.PathLike, what: str = "") -> Any:
    """`read_json` of a stage record; inside a `record_scope`, read from disk once while the file is
    unchanged (the same inode, size and times: an atomic replace by any writer makes a new file; this
    process's own writes forget it), as a copy the caller may change."""
    if not _SCOPES[0]:
        return read_json(path, what)
    key = os.path.abspath(path)
    try:
        stamp = _stamp(path)
    except OSError:
        _RECORDS.pop(key, None)
        return read_json(path, what)  # its message: not found
    hit = _RECORDS.get(key)
    if hit is None or hit[0] != stamp:
        hit = _RECORDS[key] = (stamp, read_json(path, what))  # stamped before the read: a race re-reads later
    return copy.deepcopy(hit[1])


def forget_record(path: str | os.PathLike) -> None:
    """A record this process removes (`guard.publish_dir` before it moves a folder into place) is read anew."""
    _RECORDS.pop(os.path.abspath(path), None)


def write_record_json(path: str | os.PathLike, obj: Any) -> None:
    """`write_json_atomic` of a stage record, kept as written for `read_record_json` (not read back)."""
    text = dumps_json(obj, 2)
    write_bytes_atomic(path, (text + "\n").encode())  # as write_json_atomic writes it
    if _SCOPES[0]:
        try:
            _RECORDS[os.path.abspath(path)] = (_stamp(path), json.loads(text))
        except OSError:
            pass


def write_image_atomic(path: str | os.PathLike, img: np.ndarray, jpg_quality: int = 95, png_level: int = 3,
                       fast_png: bool = False) -> None:
    """Write a PNG/JPEG (RGB order in, converted to OpenCV's BGR) through a temporary file. `png_level`:
    zlib's level (1 encodes a 640x480 photo in 35 % less time than 3, 7 % larger); `fast_png`: see
    encode_image."""
    path = Path(path)
    write_bytes_atomic(path, encode_image(img, path.suffix, jpg_quality, png_level, where=path, fast_png=fast_png))


def encode_image(img: np.ndarray, ext: str, jpg_quality: int = 95, png_level: int = 3, where="image",
                 fast_png: bool = False) -> bytes:
    """The bytes of a PNG/JPEG file of `img` (RGB order in, converted to OpenCV's BGR). `fast_png`: 8-bit
    RGB(A) PNGs through fpng (a 640x480 render in 2.6 ms against zlib level 1's 29 ms, files 14 % larger;
    any PNG reader decodes them); other PNGs through OpenCV at `png_level`."""
    ext = ext.lower()
    if fast_png and ext == ".png" and img.dtype == np.uint8 and img.ndim == 3 and img.shape[2] in (3, 4):
        import fpng
        return fpng.from_ndarray(np.ascontiguousarray(img))
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, jpg_quality] if ext in (".jpg", ".jpeg") else [cv2.IMWRITE_PNG_COMPRESSION, png_level]
    ok, buf = cv2.imencode(ext, img, params)
    if not ok:
        raise DatagenError(f"{where}: could not encode image")
    return buf.tobytes()


# The largest image datagen decodes: 2^27 pixels, a 16K equirectangular HDRI (16384x8192), 400 MB as 8-bit
# RGB. A PNG of a few MB can claim 30000x30000 (900 Mpx, several GB decoded): its header is read first.
MAX_IMAGE_PIXELS = 2**27


_PIL_QUIET = []


def _quiet_pil() -> None:
    """PIL's decompression-bomb warning off, once per process: datagen refuses images by its own limit
    (MAX_IMAGE_PIXELS, above PIL's), and a `catch_warnings` per header is slow and not thread-safe
    (`datagen inpaint` reads on several threads)."""
    if not _PIL_QUIET:
        import warnings

        from PIL import Image
        warnings.filterwarnings("ignore", category=Image.DecompressionBombWarning)
        _PIL_QUIET.append(True)


def image_header_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from the header alone (PIL; OpenEXR for .exr; the resolution line of a Radiance
    .hdr), or None for a file none of them reads (left to the decoder's own message)."""
    ext = path.suffix.lower()
    if ext == ".exr":
        try:
            import OpenEXR
            with OpenEXR.File(str(path), header_only=True) as f:
                (x0, y0), (x1, y1) = f.header()["dataWindow"]
            return int(x1) - int(x0) + 1, int(y1) - int(y0) + 1
        except Exception:
            return None
    if ext == ".hdr":  # Radiance RGBE: text header, a blank line, then e.g. "-Y 1024 +X 2048"
        try:
            with open(path, "rb") as f:
                head = f.read(65536).split(b"\n")
            line = head[head.index(b"") + 1].split()
            dims = {line[0][1:]: int(line[1]), line[2][1:]: int(line[3])}
            return dims[b"X"], dims[b"Y"]
        except (OSError, ValueError, IndexError, KeyError):
            return None
    from PIL import Image
    _quiet_pil()
    try:
        with Image.open(path) as im:
            return im.size
    except Image.DecompressionBombError:  # PIL's own bomb limit: read the size without it
        old, Image.MAX_IMAGE_PIXELS = Image.MAX_IMAGE_PIXELS, None
        try:
            with Image.open(path) as im:
                return im.size
        finally:
            Image.MAX_IMAGE_PIXELS = old
    except (OSError, ValueError, SyntaxError):
        return None


def check_image_size(path: str | os.PathLike, max_pixels: int = MAX_IMAGE_PIXELS, fix: str = "",
                     what: str = "") -> None:
    """Refuse an image whose header claims more than `max_pixels` before it is decoded (a missing or
    unreadable file is left to the decoder's message); `what` says whose limit it is."""
    size = image_header_size(Path(path))
    if size and size[0] * size[1] > max_pixels:
        w, h = size
        what = what or (f"the {max_pixels / 1e6:.0f} megapixels datagen decodes (a 16K HDRI, 16384x8192, is "
                        f"{2**27 / 1e6:.0f})")
        raise DatagenError(f"{path}: {w}x{h} ({w * h / 1e6:.0f} megapixels) by its header, more than {what}; "
                           f"{fix or 'downscale it (e.g. to 8192 px wide) or remove it'}")
    if size and min(size) < 1:
        raise DatagenError(f"{path}: {size[0]}x{size[1]} by its header, an empty image; replace or remove it")


def read_image(path: str | os.PathLike, unchanged: bool = False) -> np.ndarray:
    """Read an image; colour images come back RGB, 16-bit PNGs keep their dtype. Its header is read first:
    an image of more than MAX_IMAGE_PIXELS is refused before it is decoded."""
    path = Path(path)
    check_image_size(path)
    flag = cv2.IMREAD_UNCHANGED if unchanged else cv2.IMREAD_COLOR
    img = cv2.imread(str(path), flag)
    if img is None:
        raise DatagenError(f"{path}: missing or unreadable image")
    if img.ndim == 3 and img.shape[2] == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img


def image_size(path: str | os.PathLike) -> tuple[int, int]:
    """(width, height) from the file header alone: input checks need no full decode."""
    from PIL import Image
    try:
        with Image.open(path) as im:
            return im.size
    except (OSError, ValueError):
        raise DatagenError(f"{path}: missing or unreadable image") from None


def check_writable_dir(path: str | os.PathLike) -> Path:
    """Create `path` if needed and prove it is writable, with a clear error otherwise."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / f".write_probe_{os.getpid()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise DatagenError(f"{path}: output directory is not writable ({e.strerror}); choose another --out") from None
    return path
