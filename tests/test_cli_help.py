"""`datagen <command> --help` shows every option's default and an example that parses."""
from __future__ import annotations

import argparse
import shlex

import pytest

from datagen.cli import build_parser


def _commands():
    p = build_parser()
    sub = next(a for a in p._actions if isinstance(a, argparse._SubParsersAction))
    return p, sub.choices


@pytest.mark.parametrize("name", sorted(_commands()[1]))
def test_help_shows_defaults_and_a_working_example(name):
    parser, commands = _commands()
    c = commands[name]
    text = c.format_help()
    for a in c._actions:
        if not a.option_strings or a.dest == "help":
            continue
        assert a.help, f"{name} {a.option_strings[0]} has no help text"
        has_default = a.default is not None and a.default is not False and a.default != [None]
        if has_default:
            shown = ",".join(map(str, a.default)) if isinstance(a.default, list) else str(a.default)
            assert f"(default: {shown})" in " ".join(text.split()), f"{name} {a.option_strings[0]}: default not shown"
    example = text.split("example:")[1].strip().splitlines()[0]
    argv = shlex.split(example)
    assert argv[:2] == ["datagen", name]
    args = parser.parse_args(argv[1:])  # the example is a valid command line
    assert args.func is c.get_default("func")


def test_inpaint_says_what_its_default_does():
    """The default backend (the learned remover) runs one joint pass over M0, M4 and M8; the two passes
    (M4, then M8) are the classical backends'."""
    from datagen.inpaint.driver import DEFAULT_BACKEND
    text = " ".join(build_parser().format_help().split())
    assert DEFAULT_BACKEND == "learned" and "the learned remover (the default) in one pass over M0, M4 and M8" in text
    assert "remove markers: pass 1 with M4, pass 2 with M8" not in text
