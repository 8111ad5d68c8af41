"""The `datagen` command: one entry point, one subcommand per pipeline stage."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from pathlib import Path

from .errors import DatagenError


def _resolution(s: str) -> tuple[int, int]:
    try:
        w, h = s.lower().split("x")
        return int(w), int(h)
    except ValueError:
        raise argparse.ArgumentTypeError(f"--resolution must look like 640x480, got '{s}'") from None


def cmd_render(a) -> int:
    from .render.runner import render_dataset
    summary = render_dataset(a.recipe, a.out, split=a.split, scenes=a.scenes, views=a.views, seed=a.seed,
                             resolution=a.resolution, samples=a.samples, threads=a.threads,
                             progress=not a.no_progress)
    spv = summary.get("seconds_per_view")
    if spv:
        print("seconds per view: " + ", ".join(f"{k} {v:.2f}" for k, v in spv.items()))
    print(f"dataset: {summary['out']} ({summary['rendered']} scene(s) rendered, {summary['scenes']} in the split)")
    if summary.get("contact_sheet"):
        print(f"contact sheet: {summary['contact_sheet']}")
    return 0


def cmd_objects(a) -> int:
    from .objects import build_shipped_library
    out = build_shipped_library(Path(a.out) / "models" if not str(a.out).endswith("models") else Path(a.out))
    print(f"objects written to {out}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="datagen", description=__doc__)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = p.add_subparsers(dest="cmd", required=True)

    r = sub.add_parser("render", help="render twin marker/markerless BOP scenes with Blender")
    r.add_argument("recipe", help="recipe YAML (blender_scenes/*.yaml)")
    r.add_argument("--out", required=True, help="dataset root")
    r.add_argument("--split", default="train_pbr", help="train_pbr (default), test or val")
    r.add_argument("--scenes", type=int, help="number of scenes (overrides the recipe)")
    r.add_argument("--views", type=int, help="views per scene (overrides the recipe)")
    r.add_argument("--seed", type=int, help="recipe seed (overrides render.seed)")
    r.add_argument("--resolution", type=_resolution, help="WxH (overrides render.resolution; K is scaled)")
    r.add_argument("--samples", type=int, help="Cycles samples (overrides render.samples)")
    r.add_argument("--threads", type=int, default=0, help="Cycles threads (0: all cores)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    r.set_defaults(func=cmd_render)

    o = sub.add_parser("objects", help="rebuild the shipped procedural objects (bit-identical)")
    o.add_argument("--out", default="objects", help="folder holding models/ (default: objects)")
    o.set_defaults(func=cmd_objects)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
    try:
        return args.func(args)
    except DatagenError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; completed scenes are kept, re-run the same command to resume", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
