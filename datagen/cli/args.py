"""What every command's arguments share: the help format with defaults and an example, and the argument
types with bounds that mean something."""
from __future__ import annotations

import argparse

from ..guard import MAX_IDS, MAX_SEED, int_in


EPOCHS = int_in(1, 10_000, " epochs")
SEED = int_in(0, MAX_SEED, " (a 32-bit seed)")
IMAGES = int_in(1, 10**9, " images")


class _Help(argparse.RawDescriptionHelpFormatter):
    """Every option's default in --help (unless its help already says it), the example kept as written."""

    def _get_help_string(self, action):
        text = action.help or ""
        d = action.default
        if "default" in text or d is None or d is False or d == argparse.SUPPRESS or d == [None] \
                or not action.option_strings:
            return text
        shown = ",".join(map(str, d)) if isinstance(d, list) else d
        return f"{text} (default: {shown})"


def _command(sub, name: str, help: str, example: str, func) -> argparse.ArgumentParser:
    c = sub.add_parser(name, help=help, description=help, formatter_class=_Help, epilog=f"example:\n  {example}")
    c.set_defaults(func=func)
    return c


def _progress(c) -> None:
    c.add_argument("--no-progress", action="store_true", help="no progress bar")


def _resolution(s: str) -> tuple[int, int]:
    try:
        w, h = s.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution must look like 640x480, got '{s}'") from None


def _shard(s: str) -> tuple[int, int]:
    try:
        i, n = s.split("/")
        i, n = int(i), int(n)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--shard must look like 0/4, got '{s}'") from None
    if not (0 <= i < n <= MAX_IDS):
        raise argparse.ArgumentTypeError(f"--shard I/N needs 0 <= I < N <= {MAX_IDS} (scene ids have six digits), "
                                         f"got {s}")
    return i, n


def _size_in(lo: int, hi: int, option: str):
    """An argparse type: WxH with each side in lo..hi px."""
    def parse(s: str) -> tuple[int, int]:
        try:
            w, h = (int(v) for v in s.lower().split("x"))
        except ValueError:
            raise argparse.ArgumentTypeError(f"{option} must look like 320x240, got '{s}'") from None
        if not (lo <= w <= hi and lo <= h <= hi):
            raise argparse.ArgumentTypeError(f"{option} needs each side in {lo}..{hi} px, got {s}")
        return w, h
    return parse


def _int_list(lo: int, hi: int, what: str):
    """An argparse type: comma-separated integers like 4,8, each in lo..hi, at most 64 of them."""
    def parse(s: str) -> list[int]:
        try:
            vals = [int(x) for x in s.split(",") if x.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected comma-separated integers like 4,8, got '{s}'") from None
        bad = [v for v in vals if not lo <= v <= hi]
        if bad or not 1 <= len(vals) <= 64:
            raise argparse.ArgumentTypeError(f"expected 1 to 64 {what}, each in {lo}..{hi}, got '{s}'")
        return vals
    return parse


def _auto_or(kind):
    """An argparse type taking 'auto' (None: the callee picks) or what `kind` takes. argparse passes a
    string default through it too, so default="auto" arrives as None and prints as auto in --help."""
    def parse(s: str):
        if s == "auto":
            return None
        try:
            return kind(s)
        except argparse.ArgumentTypeError as e:
            raise argparse.ArgumentTypeError(f"'auto' or: {e}") from None
    return parse


def _float_list(s: str) -> list[float]:
    try:
        return [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers like 0,2.5,5, got '{s}'") from None
