"""Ctrl-C that stops within 3 seconds, everywhere, with one line and exit status 130.

Python runs a SIGINT handler only between bytecodes of the main thread: Cycles renders for seconds
inside C (calling back into Blender's Python, which prints a KeyboardInterrupt and carries on), and a
main thread waiting on worker processes sits in a lock that a KeyboardInterrupt never reaches. So the
decision is taken by a thread of its own, which learns of every SIGINT two ways:
- SIGINT is blocked in every thread (and so in every child process, which the parent stops) and one
  thread takes it with sigwait;
- where something unblocked it (multiprocessing's resource tracker does, in the thread that starts
  it), the thread that receives it writes to Python's wakeup fd, which a second thread reads.
Then:
- outside `hard()` it raises KeyboardInterrupt in the main thread (`finally` blocks remove this run's
  temporary folders; the CLI prints one line), and exits hard if that has not happened within
  GRACE_S;
- inside `hard()` (rendering, waiting on worker processes), or at a second Ctrl-C, it kills the child
  processes, removes the registered temporary folders and exits at once. Every output is written to
  a temporary name and renamed when whole, so a hard exit leaves a folder that the same command resumes.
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
# the soft path's limit: exits by 2.0 s plus a kill, well inside the 3 s that Ctrl-C promises
GRACE_S = 2.0
_state = {"installed": False, "hard": 0, "printed": False, "seen": False, "forwarded": 0,
          "exiting": False}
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


def _kill_children() -> None:
    import multiprocessing
    children = multiprocessing.active_children()
    for p in children:
        try:
            p.kill()
        except Exception:
            pass
    for p in children:
        p.join(0.5)


def _hard_exit() -> None:
    """Kill the child processes (and wait for them briefly, so nothing writes after), run the
    registered callbacks, remove the registered temporary folders, say the line, exit 130. The
    main thread, finding its pool broken, waits (`halt_if_exiting`) instead of starting another."""
    _state["exiting"] = True
    _kill_children()
    for cb in list(_callbacks):
        try:
            cb()
        except Exception:
            pass
    for t in list(_tmp):
        shutil.rmtree(t, ignore_errors=True)
    _kill_children()  # any started meanwhile (workers also die with their parent: worker_init)
    _say_once()
    os._exit(130)


def halt_if_exiting() -> None:
    """Where the main thread would start new work or report a broken pool: during a hard exit, wait
    for it (moments) instead."""
    if _state["exiting"]:
        threading.Event().wait()


def _decide(forward: bool) -> None:
    """One Ctrl-C: exit at once inside `hard()` or at the second one, else a KeyboardInterrupt in the
    main thread (`forward`: raise it there; otherwise the signal already reached Python's handler)."""
    if _state["hard"] or _state["seen"]:
        _hard_exit()
    _state["seen"] = True
    timer = threading.Timer(GRACE_S, _hard_exit)
    timer.daemon = True
    timer.start()
    if forward:
        _state["forwarded"] += 1  # before the wakeup byte that interrupt_main writes
        _thread.interrupt_main(signal.SIGINT)


def _sigwaiter() -> None:
    while True:
        signal.sigwait({signal.SIGINT})
        _decide(forward=True)


def _fdwaiter(fd: int) -> None:
    while True:
        for b in os.read(fd, 64):
            if b != signal.SIGINT:
                continue
            if _state["forwarded"]:  # written by interrupt_main above, not a new Ctrl-C
                _state["forwarded"] -= 1
                continue
            _decide(forward=False)


def _handler(signum, frame) -> None:
    """Python's SIGINT handler (main thread): raise, except inside `hard()`, where the waiting
    thread exits and a KeyboardInterrupt inside Blender would only be printed."""
    if not _state["hard"]:
        raise KeyboardInterrupt


def install() -> None:
    """Route SIGINT to the waiting threads; call first in the main thread, before other threads exist."""
    if _state["installed"] or threading.current_thread() is not threading.main_thread():
        return
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.signal(signal.SIGINT, _handler)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    threading.Thread(target=_sigwaiter, name="datagen-sigint", daemon=True).start()
    threading.Thread(target=_fdwaiter, args=(r,), name="datagen-sigint-fd", daemon=True).start()
    _state["installed"] = True


def spawn_context():
    """multiprocessing's spawn context for worker pools, its resource tracker started now and SIGINT
    blocked again: starting the tracker unblocks SIGINT in this thread, and the pool's threads and
    workers made after would take a terminal's Ctrl-C themselves. The tracker removes the pool's
    semaphores after a hard exit without its warning (it takes our warning options): one line."""
    import multiprocessing as mp
    from multiprocessing import resource_tracker
    quiet = "ignore:resource_tracker:UserWarning"
    sys.warnoptions.append(quiet)
    try:
        resource_tracker.ensure_running()
    finally:
        sys.warnoptions.remove(quiet)
    if _state["installed"]:
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    return mp.get_context("spawn")


def worker_init(parent: int) -> None:
    """In a worker process of `parent` (its pid): Ctrl-C is the parent's to handle (it kills the
    workers), never a traceback here; and the worker dies with its parent (Linux), so none started
    during the parent's hard exit outlives it."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if sys.platform.startswith("linux"):
        import ctypes
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        if os.getppid() != parent:  # the parent died before prctl
            os._exit(1)


def interrupted() -> bool:
    """True once a Ctrl-C came in (libraries that catch the KeyboardInterrupt raise something else)."""
    return _state["seen"]


def said() -> bool:
    """True once the interrupt line was printed (so the CLI does not print it again)."""
    return _state["printed"]


def say() -> None:
    _say_once()


def exit_now() -> None:
    """The end of a soft interrupt, once the `finally` blocks ran: the line, flushed output, exit 130
    without the interpreter's teardown (2 s and more with torch loaded on a busy machine)."""
    _say_once()
    for f in (sys.stdout, sys.stderr):
        try:
            f.flush()
        except Exception:
            pass
    os._exit(130)


@contextmanager
def hard():
    """Ctrl-C inside this block exits at once: rendering (Blender would swallow a KeyboardInterrupt)
    and waiting on worker processes (a KeyboardInterrupt cannot reach a thread waiting on a lock)."""
    _state["hard"] += 1
    try:
        yield
    finally:
        halt_if_exiting()  # what escapes (a pool broken by the kill) is no message: the exit comes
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
    """Run `callback` (shut a Ray cluster down, remove the workers' temporary folders) at a hard exit
    inside this block, after the child processes were killed."""
    _callbacks.append(callback)
    try:
        yield
    finally:
        _callbacks.remove(callback)
