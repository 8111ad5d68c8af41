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


def _int_list(s: str) -> list[int]:
    try:
        return [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers like 4,8, got '{s}'") from None


def cmd_masks(a) -> int:
    from .mask_stage import make_masks
    rec = make_masks(a.dataset, a.split, a.variant, a.dilations, a.element, a.markers, a.depth_tol_rel,
                     progress=not a.no_progress)
    print(f"masks: {rec['images']} images, {rec['markers']} markers -> {', '.join(rec['folders'])} "
          f"(settings in {Path(a.dataset) / 'masks.json'})")
    return 0


def cmd_inpaint(a) -> int:
    from .inpaint.driver import inpaint_dataset
    rec = inpaint_dataset(a.dataset, a.split, a.variant, a.backend, a.name, a.mode, a.lama_weights, a.device,
                          progress=not a.no_progress)
    print(f"inpaint: {rec['images']} images with {rec['backend']} ({rec['mode']}) -> {rec['name']}/ in "
          f"{rec['seconds']:.1f} s (settings in {Path(a.dataset) / 'inpaint.json'})")
    if a.report:
        _fidelity(a.dataset, a.report, a.split, a.variant, a.report_backends or [a.backend], a.max_images,
                  a.lama_weights, a.device)
    return 0


def _fidelity(dataset, out, split, variant, backends, max_images, lama_weights, device):
    from .inpaint.fidelity import fidelity_report
    rep = fidelity_report(dataset, out, split, variant, backends, max_images, lama_weights, device)
    print((Path(out) / "fidelity.md").read_text())
    print(f"report: {Path(out) / 'fidelity.json'}, {Path(out) / 'fidelity.md'}, {Path(out) / 'fidelity_sheet.png'}")
    return rep


def cmd_fidelity(a) -> int:
    _fidelity(a.dataset, a.out, a.split, a.variant, a.backends, a.max_images, a.lama_weights, a.device)
    return 0


def cmd_bench(a) -> int:
    from .bench import run_bench
    run_bench(Path(a.dataset), Path(a.out))
    print((Path(a.out) / "bench.md").read_text())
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

    m = sub.add_parser("masks", help="marker masks M0/M4/M8 from known 3D marker positions and depth")
    m.add_argument("dataset", help="BOP dataset root")
    m.add_argument("--split", default="train_pbr")
    m.add_argument("--variant", default="marker", help="marker (fixed layout) or markeraug; names the output")
    m.add_argument("--dilations", type=_int_list, default=[4, 8], help="dilation counts (default 4,8)")
    m.add_argument("--element", default="cross", help="structuring element: cross (4-neighbour), square, disk")
    m.add_argument("--markers", type=Path, help="markers file for datasets not rendered by datagen (README)")
    m.add_argument("--depth-tol-rel", type=float, default=0.5,
                   help="visibility tolerance in marker radii (plus depth_scale)")
    m.add_argument("--no-progress", action="store_true")
    m.set_defaults(func=cmd_masks)

    from .inpaint.backends import BACKENDS
    from .inpaint.driver import DEFAULT_BACKEND, DEFAULT_MODE
    from .inpaint.passes import MODES
    i = sub.add_parser("inpaint", help="remove markers: pass 1 with M4, pass 2 with M8")
    i.add_argument("dataset")
    i.add_argument("--split", default="train_pbr")
    i.add_argument("--variant", default="marker")
    i.add_argument("--backend", default=DEFAULT_BACKEND, help=f"one of {sorted(BACKENDS)}")
    i.add_argument("--name", default="rgb_inpaint", help="output image folder per scene")
    i.add_argument("--mode", default=DEFAULT_MODE, choices=MODES,
                   help="paper (M4 then M8), ring, feather (default), 4x or 8x only")
    i.add_argument("--lama-weights", help="TorchScript big-lama file (backend lama)")
    i.add_argument("--device", default="auto", help="torch device for lama: auto, cpu, cuda")
    i.add_argument("--report", help="also write the fidelity report to this folder")
    i.add_argument("--report-backends", type=lambda s: s.split(","), help="backends compared in the report")
    i.add_argument("--max-images", type=int, help="images measured in the report")
    i.add_argument("--no-progress", action="store_true")
    i.set_defaults(func=cmd_inpaint)

    f = sub.add_parser("fidelity", help="inpainting fidelity against the markerless twin")
    f.add_argument("dataset")
    f.add_argument("--out", required=True)
    f.add_argument("--split", default="train_pbr")
    f.add_argument("--variant", default="marker")
    f.add_argument("--backends", type=lambda s: s.split(","), default=["telea", "ns", "biharmonic", "fsr"])
    f.add_argument("--max-images", type=int)
    f.add_argument("--lama-weights")
    f.add_argument("--device", default="auto")
    f.set_defaults(func=cmd_fidelity)

    b = sub.add_parser("bench", help="per-stage speed on a rendered dataset (JSON + markdown)")
    b.add_argument("dataset", nargs="?", default="output/default")
    b.add_argument("--out", default="output/bench")
    b.set_defaults(func=cmd_bench)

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
