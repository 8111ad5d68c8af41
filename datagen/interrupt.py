"""Ctrl-C that stops within seconds, everywhere, with one line and exit status 130.

Python runs a SIGINT handler only between bytecodes of the main thread, and Cycles renders for
seconds inside C, calling back into Blender's Python, which prints the KeyboardInterrupt and
carries on. So SIGINT is blocked in every thread and taken by one waiting thread instead:
- outside rendering it raises KeyboardInterrupt in the main thread (`finally` blocks remove this
  run's temporary folders; the CLI prints one line), and exits hard if that has not happened
  within a few seconds;
- inside `rendering()` it kills the worker processes, removes the registered temporary folders
  and exits at once. Every output is written to a temporary name and renamed when whole, so a
  hard exit leaves a folder that the same command resumes.
Child processes inherit the blocked signal; they are stopped by the parent.
"""
from __future__ import annotations

import _thread
import os
import shutil
import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

MESSAGE = "interrupted; completed work is kept, re-run the same command to resume"
GRACE_S = 4.0
_state = {"installed": False, "hard": 0, "printed": False}
_tmp: set[Path] = set()
_callbacks: list = []


def _say_once() -> None:
    if not _state["printed"]:
        _state["printed"] = True
        try:
            sys.stderr.write(f"{MESSAGE}\n")
            sys.stderr.flush()
        except Exception:
            pass


def _hard_exit() -> None:
    import multiprocessing
    for cb in list(_callbacks):
        try:
            cb()
        except Exception:
            pass
    for p in multiprocessing.active_children():
        try:
            p.kill()
        except Exception:
            pass
    for t in list(_tmp):
        shutil.rmtree(t, ignore_errors=True)
    _say_once()
    os._exit(130)


def _waiter() -> None:
    while True:
        signal.sigwait({signal.SIGINT})
        if _state["hard"]:
            _hard_exit()
        _thread.interrupt_main(signal.SIGINT)
        timer = threading.Timer(GRACE_S, _hard_exit)
        timer.daemon = True
        timer.start()


def install() -> None:
    """Route SIGINT to the waiting thread; call first in the main thread, before other threads exist."""
    if _state["installed"] or threading.current_thread() is not threading.main_thread():
        return
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    threading.Thread(target=_waiter, name="datagen-sigint", daemon=True).start()
    _state["installed"] = True


def said() -> bool:
    """True once the interrupt line was printed (so the CLI does not print it again)."""
    return _state["printed"]


def say() -> None:
    _say_once()


@contextmanager
def rendering():
    """Ctrl-C inside this block exits at once (Blender would swallow a KeyboardInterrupt)."""
    _state["hard"] += 1
    try:
        yield
    finally:
        _state["hard"] -= 1


@contextmanager
def temporary(path: Path):
    """A temporary folder of this run: removed if a hard exit happens while it exists."""
    _tmp.add(Path(path))
    try:
        yield Path(path)
    finally:
        _tmp.discard(Path(path))


@contextmanager
def on_interrupt(callback):
    """Run `callback` (e.g. shut a Ray cluster down) before a hard exit inside this block."""
    _callbacks.append(callback)
    try:
        yield
    finally:
        _callbacks.remove(callback)
