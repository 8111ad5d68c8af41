"""The `datagen` command. Ctrl-C is routed before the libraries load (numpy, OpenCV and, for some
commands, torch and bpy take a second or more), so a Ctrl-C even then ends with one line and exit
status 130, not a traceback."""
from __future__ import annotations

from . import interrupt  # the standard library only


def main() -> int:
    interrupt.install()
    try:
        from .cli import main as cli_main
    except BaseException as e:  # numpy's extension turns a KeyboardInterrupt in its init into an ImportError
        if isinstance(e, KeyboardInterrupt) or interrupt.interrupted():
            interrupt.exit_now()
        raise
    return cli_main()
