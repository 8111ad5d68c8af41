"""The dataset commands: `validate`, `export`, `variants`, `perturb` and `bop-toolkit`."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ..errors import DatagenError
from ..guard import MAX_IDS, int_in
from .args import _command, _progress, _float_list


def cmd_validate(a) -> int:
    from ..bop.validate import validate
    if not Path(a.dataset).is_dir():
        raise DatagenError(f"{a.dataset}: dataset folder not found")
    rep = validate(a.dataset, a.split)
    for p in rep.problems[: a.max_problems]:
        print(p)
    if len(rep.problems) > a.max_problems:
        print(f"... and {len(rep.problems) - a.max_problems} more")
    c = rep.checked
    print(f"{'OK' if rep.ok else 'INVALID'}: {a.dataset}: {len(rep.problems)} problem(s) in {c['splits']} split(s), "
          f"{c['scenes']} scene(s), {c['images']} image(s), {c['instances']} instance(s), {c['models']} model(s)")
    return 0 if rep.ok else 1


def _add_validate(sub) -> None:
    va = _command(sub, "validate", "check any BOP dataset; exit 1 with a report of every problem",
                  "datagen validate output/default --split train_pbr", cmd_validate)
    va.add_argument("dataset", help="BOP dataset root")
    va.add_argument("--split", action="append", help="split(s) to check (default: all)")
    va.add_argument("--max-problems", type=int_in(0, MAX_IDS, " lines"), default=200, help="problems printed")


def cmd_export(a) -> int:
    from ..export.layout import export_dataset
    m = export_dataset(a.dataset, a.out, a.trainer, a.name, a.fps_count, a.jpg_quality, progress=not a.no_progress)
    d = m["disk"]
    print(f"exported {a.dataset} for {m['trainer']} as '{m['name']}' -> {a.out} "
          f"(objects {m['objects']}; {d['new_bytes'] / 1e6:.1f} MB new, {d['apparent_bytes'] / 1e6:.1f} MB as copies)")
    print(f"next: {Path(a.out) / 'TRAINING.md'}")
    return 0


def _add_export(sub) -> None:
    ex = _command(sub, "export", "a dataset laid out for GDR-Net, GDRNPP or ZebraPose, with their targets",
                  "datagen export study/variants/III --for gdrnpp --out export/dgiii", cmd_export)
    ex.add_argument("dataset", help="a datagen dataset (render, variant or perturbed)")
    ex.add_argument("--for", dest="trainer", required=True, help="gdrnet, gdrnpp or zebrapose")
    ex.add_argument("--out", required=True, help="export folder (new)")
    ex.add_argument("--name", help="dataset name for the trainer (lowercase letters/digits; default dg<folder>)")
    ex.add_argument("--fps-count", type=int, default=64, help="farthest points per object (GDR-Net NUM_REGIONS)")
    ex.add_argument("--jpg-quality", type=int, default=95, help="JPEG quality of the re-encoded training rgb")
    _progress(ex)


def cmd_variants(a) -> int:
    from ..variants import build_variants
    s = build_variants(a.render_dir, a.out, a.mix, a.inpaint_backend, a.inpaint_mode, a.seed,
                       a.variants, progress=not a.no_progress)
    if s.get("note"):
        print(f"note: {s['note']}", file=sys.stderr)
    for v, m in s["variants"].items():
        print(f"{v:>3}: {m['description']}: {m['counts']['images']} images -> {Path(a.out) / v}")
    d = s["disk"]
    print(f"disk: {d['all_variants_new_bytes'] / 1e6:.1f} MB new for all variants (as copies they would take "
          f"{d['all_variants_as_copies'] / 1e6:.1f} MB; one variant {d['one_variant_copy'] / 1e6:.1f} MB)")
    return 0


def _add_variants(sub) -> None:
    vr = _command(sub, "variants", "training variants I-V as BOP datasets",
                  "datagen variants output/default --out output/variants --mix 0.5", cmd_variants)
    vr.add_argument("render_dir", help="a datagen render (train_pbr/, optional test/) or a `datagen capture`")
    vr.add_argument("--out", required=True, help="folder of the variants I..V")
    vr.add_argument("--mix", type=float, default=0.5, help="fraction of V's scenes taken from II (rest from IV)")
    vr.add_argument("--inpaint-backend", help="backend for III (default: the inpaint default, learned, or the "
                    "backend an existing III or the render's rgb_inpaint/ was made with)")
    vr.add_argument("--inpaint-mode", help="second-pass mode for III (default: the inpaint default)")
    vr.add_argument("--seed", type=int, default=0, help="seed of V's scene choice")
    vr.add_argument("--variants", type=lambda s: s.split(","), help="subset, e.g. I,II,III (default: all; a "
                    "`datagen capture` gives II,III)")
    _progress(vr)


def cmd_perturb(a) -> int:
    from ..perturb import PAPER_GRID, perturb_dataset, perturb_grid
    if a.grid or len(a.sigma_r) > 1 or len(a.sigma_t) > 1:
        sr = PAPER_GRID["sigma_r"] if a.grid and a.sigma_r == [None] else a.sigma_r
        st = PAPER_GRID["sigma_t"] if a.grid and a.sigma_t == [None] else a.sigma_t
        recs = perturb_grid(a.dataset, a.out, sr, st, a.seed, a.model)
    else:
        if a.sigma_r == [None] or a.sigma_t == [None]:
            raise DatagenError("give --sigma-r and --sigma-t (or --grid for the paper's grid)")
        recs = [perturb_dataset(a.dataset, a.out, a.sigma_r[0], a.sigma_t[0], a.seed, a.model)]
    for r in recs:
        print(f"sigma_R {r['sigma_r_deg']:g} deg, sigma_t {r['sigma_t_mm']:g} mm ({r['model']}): {r['instances']} "
              f"instances, mean angle {r['measured']['mean_angle_deg']:.2f} deg, dt std "
              f"{[round(x, 2) for x in r['measured']['dt_std_mm']]} mm")
    return 0


def _add_perturb(sub) -> None:
    pe = _command(sub, "perturb", "Gaussian label noise (one dataset, or a sigma_R x sigma_t grid)",
                  "datagen perturb output/variants/I --out output/noise --grid", cmd_perturb)
    pe.add_argument("dataset", help="a BOP dataset (e.g. variant I)")
    pe.add_argument("--out", required=True, help="noisy dataset folder (a grid: folder of datasets)")
    pe.add_argument("--sigma-r", type=_float_list, default=[None], help="deg; a list makes a grid")
    pe.add_argument("--sigma-t", type=_float_list, default=[None], help="mm; a list makes a grid")
    pe.add_argument("--grid", action="store_true", help="the paper's grid: sigma_R 0,2.5,5 x sigma_t 0,2,4,8")
    pe.add_argument("--seed", type=int, default=0, help="noise seed")
    pe.add_argument("--model", default="axis", help="axis, euler or annotation")


def cmd_bop_toolkit(a) -> int:
    from ..bop.toolkit import run_toolkit
    return run_toolkit(a.dataset, a.toolkit, a.name, a.script, a.args, a.python)


def _add_bop_toolkit(sub) -> None:
    bt = _command(sub, "bop-toolkit", "run a BOP toolkit script, unchanged, on a datagen dataset registered by name",
                  "datagen bop-toolkit output/variants/I --toolkit ~/bop_toolkit --name dgi check_results_bop19.py "
                  "--result_filenames=datagenposeS0_dgi-test.csv", cmd_bop_toolkit)
    bt.add_argument("dataset", help="BOP dataset root (render, variant, export)")
    bt.add_argument("--toolkit", required=True, help="folder of a bop_toolkit checkout")
    bt.add_argument("--name", required=True, help="the dataset's name for the toolkit (as in METHOD_NAME-test.csv)")
    bt.add_argument("--python", help="Python that has the toolkit's requirements (default: this one)")
    bt.add_argument("script", help="a script path, or a name in TOOLKIT/scripts")
    bt.add_argument("args", nargs=argparse.REMAINDER, help="the script's own arguments")
