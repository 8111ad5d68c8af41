"""The `datagen` command: one entry point, one subcommand per pipeline stage."""
from __future__ import annotations

import argparse
import logging
import sys

from ..errors import DatagenError
from .args import _command
from .bench import _add_bench, _add_bench_pose
from .data import _add_bop_toolkit, _add_export, _add_perturb, _add_validate, _add_variants
from .pose import _add_evaluate, _add_predict, _add_real_split, _add_real_test, _add_study, _add_train
from .removal import _add_fidelity, _add_inpaint, _add_masks, _add_train_remover
from .render import _add_image_stats, _add_objects, _add_render, _add_sheet_materials


def build_parser() -> argparse.ArgumentParser:
    """Every command's options sit with the command (`_add_<command>` beside `cmd_<command>`)."""
    p = argparse.ArgumentParser(prog="datagen", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="cmd", required=True)
    _add_render(sub)
    _add_masks(sub)
    _add_inpaint(sub)
    _add_fidelity(sub)
    _add_train_remover(sub)
    _add_bench_pose(sub)
    _add_bench(sub)
    _add_validate(sub)
    _add_export(sub)
    _add_variants(sub)
    _add_perturb(sub)
    _add_train(sub)
    _add_predict(sub)
    _add_evaluate(sub)
    _add_study(sub)
    _add_real_test(sub)
    _add_real_split(sub)
    _add_bop_toolkit(sub)
    from ..capture import add_parser as add_capture
    add_capture(sub, _command)
    _add_sheet_materials(sub)
    _add_image_stats(sub)
    _add_objects(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    from .. import interrupt
    from ..fileio import record_scope
    interrupt.install()  # before any library starts threads: SIGINT goes to one waiting thread
    try:
        args = build_parser().parse_args(argv)
        logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                            format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
        with record_scope():  # one command: each stage record read once while unchanged
            return args.func(args)
    except DatagenError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:  # a file removed under a running command
        print(f"error: {e.filename or 'a file'}: not found (removed while datagen ran?); rerun the same command",
              file=sys.stderr)
        return 2
    except OSError as e:  # the environment, not the input: a full disk, a file made unwritable
        from ..links import WRITE_ERRNOS
        # a full disk names the file being written: a copy's or link's destination, not its source
        where = (e.filename2 if e.errno in WRITE_ERRNOS and e.filename2 else e.filename) or "output"
        print(f"error: {where}: {e.strerror or e}; fix it (free space, permissions) and rerun the same command "
              f"to resume: finished work is kept", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        interrupt.exit_now()  # this run's finally blocks ran; Python's own teardown (seconds with torch) is skipped

