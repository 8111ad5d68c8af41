"""The `datagen` command: one entry point, one subcommand per pipeline stage."""
from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from .errors import DatagenError
from .guard import MAX_IDS, MAX_SEED, check_out, float_in, int_in, output_lock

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


def cmd_render(a) -> int:
    from .render.runner import render_dataset
    summary = render_dataset(a.recipe, a.out, split=a.split, scenes=a.scenes, views=a.views, seed=a.seed,
                             resolution=a.resolution, samples=a.samples, threads=a.threads,
                             progress=not a.no_progress, workers=a.workers,
                             max_scenes_per_worker=a.max_scenes_per_worker, executor=a.executor,
                             address=a.address, shard=a.shard, device=a.device, gpus=a.gpus, twins=a.twins,
                             bop_dataset=a.bop_dataset, denoiser=a.denoiser)
    d = summary["device"]
    print(f"device: {d['type']} ({', '.join(d['names']) or 'CPU'})")
    spv = summary.get("seconds_per_view")
    if spv:
        print("seconds per view: " + ", ".join(f"{k} {v:.2f}" for k, v in spv.items()))
    print(f"dataset: {summary['out']} ({summary['rendered']} scene(s) rendered, {summary['scenes']} in the split)")
    if summary.get("contact_sheet"):
        print(f"contact sheet: {summary['contact_sheet']}")
    return 0


def _add_render(sub) -> None:
    r = _command(sub, "render", "render twin marker/markerless BOP scenes with Blender",
                 "datagen render blender_scenes/default.yaml --out output/default", cmd_render)
    r.add_argument("recipe", help="recipe YAML (blender_scenes/*.yaml)")
    r.add_argument("--out", required=True, help="dataset root")
    r.add_argument("--split", default="train_pbr", help="train_pbr, test or val")
    r.add_argument("--scenes", type=int, help="number of scenes (default: the recipe's)")
    r.add_argument("--views", type=int, help="views per scene (default: the recipe's)")
    r.add_argument("--seed", type=int, help="recipe seed (default: render.seed)")
    r.add_argument("--resolution", type=_resolution, help="WxH, K is scaled (default: render.resolution)")
    r.add_argument("--samples", type=int, help="Cycles samples (default: render.samples)")
    r.add_argument("--threads", type=int_in(0, 1024, " (0: all cores)"), default=0, help="Cycles threads (0: all cores)")
    r.add_argument("--workers", type=int_in(1, 256, " processes"), default=1,
                   help="scenes rendered in this many processes")
    r.add_argument("--max-scenes-per-worker", type=int_in(1, MAX_IDS, " scenes"),
                   help="restart a worker after this many scenes (flat memory)")
    r.add_argument("--executor", default="local", help="local or ray")
    r.add_argument("--address", help="Ray cluster address (default: a local Ray instance)")
    r.add_argument("--shard", type=_shard, help="I/N: render scenes with id %% N == I (job arrays, e.g. SLURM)")
    r.add_argument("--device", help="Cycles device: auto (OptiX, CUDA, HIP, oneAPI, Metal, then CPU), cpu, cuda, "
                   "optix, hip, oneapi, metal (default: render.device, auto)")
    r.add_argument("--gpus", type=_int_list(0, 63, "GPU indices"), help="GPUs of that type to use, e.g. 0,1 (default: all; with "
                   "--workers, one per worker)")
    r.add_argument("--twins", choices=["influence", "full"], help="marker twins rendered only where their markers "
                   "can change the image, or in full (default: render.twins, influence)")
    r.add_argument("--denoiser", choices=["none", "oidn", "optix"], help="denoiser (default: render.denoiser; "
                   "default.yaml: oidn)")
    r.add_argument("--bop-dataset", metavar="DIR", help="a BOP dataset (models/, models_info.json, camera.json): "
                   "render its objects, all of them targets, with its camera instead of the recipe's "
                   "(objects.bop_dataset; e.g. with blender_scenes/bop_pbr.yaml)")
    _progress(r)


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


def cmd_sheet_materials(a) -> int:
    from . import appearance
    from .guard import check_own_files, check_out, record_own_files
    from .render.sheet import render_sheet
    out = check_out(a.out, "--out")
    names = [f"{label}.png" for label in [*appearance.FAMILIES, *(Path(p).stem for p in appearance.hdri_files(None))]]
    names.append("materials_sheet.png")
    check_own_files(out, names, "sheet-materials")  # a user's files of these names are never replaced
    res = render_sheet(out, a.size, a.samples, a.seed, a.threads)
    record_own_files(out, [Path(p).name for p in [*res["tiles"].values(), res["sheet"]]], "sheet-materials")
    print(f"{len(res['tiles'])} tiles in {out}; sheet: {res['sheet']}")
    return 0


def _add_sheet_materials(sub) -> None:
    sm = _command(sub, "sheet-materials", "render every material family and bundled HDRI into a labelled sheet",
                  "datagen sheet-materials --out output/materials --size 320x240", cmd_sheet_materials)
    sm.add_argument("--out", required=True, help="folder for the tiles and materials_sheet.png")
    sm.add_argument("--size", type=_size_in(16, 2048, "--size"), default=(160, 120),
                    help="WxH of each tile, each side 16..2048 px (the sheet is 4 tiles wide)")
    sm.add_argument("--samples", type=int_in(1, 65_536, " (Cycles' limit)"), default=16, help="Cycles samples per tile")
    sm.add_argument("--seed", type=SEED, default=0, help="seed of the families' parameters and of Cycles")
    sm.add_argument("--threads", type=int_in(0, 1024, " (0: all cores)"), default=0, help="CPU threads (0: all cores)")


def cmd_image_stats(a) -> int:
    from .fileio import write_bytes_atomic, write_json_atomic
    from .guard import check_out
    from .imstats import summarise, table
    sets = {}
    for item in a.sets:
        name, sep, source = item.partition("=")
        if not sep or not name or not source:
            raise DatagenError(f"image-stats: '{item}' is not NAME=SOURCE (e.g. realistic=output/default, "
                               f"photos=skimage)")
        if name in sets:
            raise DatagenError(f"image-stats: the set name '{name}' is given twice; give each set its own name")
        sets[name] = source
    res = summarise(sets, a.n, a.short_side)
    text = table(res)
    if a.out:
        out = check_out(a.out, "--out", tuple(v for v in sets.values() if v != "skimage"))
        out.mkdir(parents=True, exist_ok=True)
        write_json_atomic(out / "image_stats.json", res)
        write_bytes_atomic(out / "image_stats.md", (text + "\n").encode())
    print(text)
    return 0


def _add_image_stats(sub) -> None:
    st = _command(sub, "image-stats", "saturation, colourfulness, power-spectrum slope, peak and step, and noise sigma "
                  "of image sets",
                  "datagen image-stats realistic=output/default photos=skimage --short-side 480", cmd_image_stats)
    st.add_argument("sets", nargs="+", help="NAME=SOURCE: a dataset (its markerless rgb/), a folder of images, "
                    "or 'skimage' (its six bundled colour photographs)")
    st.add_argument("--n", type=int_in(1, 100_000), default=50, help="images per set (the first, in order)")
    st.add_argument("--short-side", type=int_in(64, 8192, " px (the spectrum's band needs 64)"), default=None,
                    help="resize every image to this short side first (compare sets at one scale)")
    st.add_argument("--out", default=None, help="folder for image_stats.json and image_stats.md")


def cmd_objects(a) -> int:
    from .objects import build_shipped_library, build_unseen_library
    root = check_out(a.out, "--out")
    with output_lock(root):
        if a.unseen:
            out = build_unseen_library(root)
            print(f"unseen objects written to {out}, their camera to {root / 'camera.json'} "
                  f"(datagen render blender_scenes/bop_pbr.yaml --bop-dataset {a.out})")
            return 0
        out = build_shipped_library(root / "models" if not str(a.out).endswith("models") else root)
    print(f"objects written to {out}")
    return 0


def _add_objects(sub) -> None:
    o = _command(sub, "objects", "rebuild the shipped procedural objects (bit-identical)",
                 "datagen objects --out objects", cmd_objects)
    o.add_argument("--out", default="objects", help="folder holding models/")
    o.add_argument("--unseen", action="store_true", help="instead, three objects no shipped recipe renders and "
                   "their camera (fx != fy), a BOP dataset for --bop-dataset: the learned remover's held-out "
                   "objects (docs/removal.md)")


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


def cmd_masks(a) -> int:
    from .markers.stage import make_masks
    rec = make_masks(a.dataset, a.split, a.variant, a.dilations, a.element, a.markers, a.depth_tol_rel,
                     progress=not a.no_progress, depth=a.depth)
    print(f"masks: {rec['images']} images, {rec['markers']} markers -> {', '.join(rec['folders'])} "
          f"({rec['scenes_made']} scene(s) made, the others were up to date; settings in "
          f"{Path(a.dataset) / 'masks.json'})")
    return 0


def _add_masks(sub) -> None:
    m = _command(sub, "masks", "marker masks M0/M4/M8 from known 3D marker positions and depth",
                 "datagen masks output/default --variant marker --dilations 4,8", cmd_masks)
    m.add_argument("dataset", help="BOP dataset root")
    m.add_argument("--split", default="train_pbr", help="split folder")
    m.add_argument("--variant", default="marker", help="marker (fixed layout) or markeraug; names the output")
    m.add_argument("--dilations", type=_int_list(0, 100, "dilation counts"), default=[4, 8],
                   help="dilation counts (one pixel each)")
    m.add_argument("--element", default="cross", help="structuring element: cross (4-neighbour), square, disk")
    m.add_argument("--markers", type=Path, help="markers file for datasets not rendered by datagen (docs/markers-and-masks.md)")
    m.add_argument("--depth-tol-rel", type=float_in(0, 100, " marker radii"), default=0.5,
                   help="visibility tolerance in marker radii (plus depth_scale)")
    m.add_argument("--depth", default="exact", choices=["exact", "sensor"],
                   help="depth the visibility test reads: the twin's exact depth, or the depth sensor's "
                        "(depth_sensor_<variant>/, a render with sensor.depth: kinect_azure or stereo), as on a real capture")
    _progress(m)


def cmd_inpaint(a) -> int:
    from .inpaint.driver import inpaint_dataset
    rec = inpaint_dataset(a.dataset, a.split, a.variant, a.backend, a.name, a.mode, a.lama_weights, a.device,
                          progress=not a.no_progress, remover=a.remover, workers=a.workers, threads=a.threads)
    if rec.get("note"):
        print(f"note: {rec['note']}", file=sys.stderr)
    if rec.get("redone_because"):
        print(f"note: {a.name}/ was made with other options ({', '.join(rec['redone_because'])}: e.g. a retrained "
              f"remover model, which a newer datagen ships); {rec['scenes_made']} scene(s) redone with these",
              file=sys.stderr)
    print(f"inpaint: {rec['images']} images with {rec['backend']} ({rec['mode']}) -> {rec['name']}/ in "
          f"{rec['seconds']:.1f} s ({rec['scenes_made']} scene(s) made, the others were up to date; settings in "
          f"{Path(a.dataset) / 'inpaint.json'})")
    if rec["images_made"]:
        ms = rec["seconds_per_image"]
        print(f"inpaint: {rec['images_made'] / rec['wall_seconds']:.1f} images per second end to end "
              f"({rec['wall_seconds']:.1f} s, loading the model and planning included; "
              f"{rec['images_made'] / max(rec['seconds'], 1e-9):.1f} per second once started; {rec['workers']} "
              f"process{'es' if rec['workers'] > 1 else ''} of {rec['threads']} image thread"
              f"{'s' if rec['threads'] > 1 else ''}); per image and thread "
              + ", ".join(f"{k} {1000 * v:.1f} ms" for k, v in ms.items()))
    if a.report:
        _fidelity(a.dataset, a.report, a.split, a.variant, a.report_backends or [rec["backend"]], a.max_images,
                  a.lama_weights, a.device, a.remover)
    return 0


def _add_inpaint(sub) -> None:
    from .inpaint.backends import BACKENDS
    from .inpaint.driver import DEFAULT_BACKEND, DEFAULT_MODE
    from .inpaint.passes import MODES
    i = _command(sub, "inpaint", f"remove markers: the {DEFAULT_BACKEND} remover (the default) in one pass over M0, "
                 f"M4 and M8, or a classical backend in two passes (M4, then M8 as --mode says)",
                 "datagen inpaint output/default --report output/fidelity", cmd_inpaint)
    i.add_argument("dataset", help="BOP dataset root (masks made with `datagen masks`)")
    i.add_argument("--split", default="train_pbr", help="split folder")
    i.add_argument("--variant", default="marker", help="the marker images' variant (as given to `datagen masks`)")
    i.add_argument("--backend", help=f"one of {sorted(BACKENDS)} (default: {DEFAULT_BACKEND}, or the backend an "
                   f"existing --name folder was made with)")
    i.add_argument("--name", default="rgb_inpaint", help="output image folder per scene")
    i.add_argument("--mode", choices=MODES, help=f"second pass of the classical backends: paper (M4 then M8), ring, "
                   f"feather, or 4x / 8x alone (default: {DEFAULT_MODE}; the learned remover runs its own)")
    i.add_argument("--lama-weights", help="TorchScript big-lama file (backend lama)")
    i.add_argument("--remover", help="model file from `datagen train-remover` (backend learned; default: the "
                   "shipped model, built by `make remover`)")
    i.add_argument("--device", default="auto", help="torch device for lama and learned: auto, cpu, cuda")
    i.add_argument("--report", help="also write the fidelity report to this folder")
    i.add_argument("--report-backends", type=lambda s: s.split(","), help="backends compared in the report "
                   "(default: --backend)")
    i.add_argument("--max-images", type=IMAGES, help="images measured in the report (default: all)")
    i.add_argument("--workers", type=int, help="processes inpainting scenes at once, each removing images on "
                   "one thread per core it has (0: one process per core; default: one per two cores and per 100 "
                   "images, at most one per scene); the images are the same")
    i.add_argument("--threads", type=int, help="image threads per process (default: the cores a process has, "
                   "at most 4); the images are the same")
    _progress(i)


def _fidelity(dataset, out, split, variant, backends, max_images, lama_weights, device, remover=None):
    from .inpaint.fidelity import fidelity_report
    rep = fidelity_report(dataset, out, split, variant, backends, max_images, lama_weights, device,
                          remover=remover)
    print((Path(out) / "fidelity.md").read_text())
    print(f"report: {Path(out) / 'fidelity.json'}, {Path(out) / 'fidelity.md'}, {Path(out) / 'fidelity_sheet.png'}")
    return rep


def cmd_fidelity(a) -> int:
    from .inpaint.learned import DEFAULT_MODEL
    backends = a.backends or ["telea", "ns", "biharmonic", "fsr"] + (["learned"] if a.remover or DEFAULT_MODEL.is_file()
                                                                     else [])
    _fidelity(a.dataset, a.out, a.split, a.variant, backends, a.max_images, a.lama_weights, a.device, a.remover)
    return 0


def _add_fidelity(sub) -> None:
    f = _command(sub, "fidelity", "inpainting fidelity against the markerless twin",
                 "datagen fidelity output/default --out output/fidelity --backends telea,fsr", cmd_fidelity)
    f.add_argument("dataset", help="a datagen render with masks")
    f.add_argument("--out", required=True, help="report folder (fidelity.json, .md, sheet)")
    f.add_argument("--split", default="train_pbr", help="split folder")
    f.add_argument("--variant", default="marker", help="marker twin measured")
    f.add_argument("--backends", type=lambda s: s.split(","),
                   help="comma-separated backends (default: telea,ns,biharmonic,fsr and learned when its model is built)")
    f.add_argument("--max-images", type=IMAGES, help="images measured (default: all)")
    f.add_argument("--lama-weights", help="TorchScript big-lama file (backend lama)")
    f.add_argument("--remover", help="model file for backend learned (default: the shipped model)")
    f.add_argument("--device", default="auto", help="torch device for lama and learned")


def cmd_train_remover(a) -> int:
    from .inpaint.remover_train import train_remover
    n = train_remover(a.dataset, a.out, a.steps, a.batch, a.crop, a.lr, a.seed, a.device, a.split, a.variants,
                      a.reach, a.threads, progress=not a.no_progress, widths=a.widths,
                      workers=a.workers)
    print(f"train-remover: {n['pairs']} twin pairs ({', '.join(n['variants'])}) of {', '.join(a.dataset)}, {n['steps']} steps "
          f"on {n['device']} in {n['seconds']:.0f} s ({n['loader_workers']} crop worker(s)); PSNR on 64 check crops (support): raw "
          f"{n['check_crops_psnr_raw']:.2f} dB -> {n['check_crops_psnr_model']:.2f} dB -> {a.out}")
    return 0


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


def _add_train_remover(sub) -> None:
    tm = _command(sub, "train-remover", "train the learned marker remover on a render's twin pairs",
                  "datagen train-remover output/default --out remover.pt", cmd_train_remover)
    tm.add_argument("dataset", nargs="+", help="datagen renders (rgb/ and its marker twins); several recipes or "
                    "room styles teach the remover more than one")
    tm.add_argument("--out", required=True, help="model file to write (weights-only torch file)")
    tm.add_argument("--steps", type=int_in(1, 10_000_000, " training steps"), default=3000, help="training steps")
    tm.add_argument("--batch", type=int_in(1, 4096, " crops per step"), default=16, help="crops per step")
    tm.add_argument("--crop", type=int_in(16, 1024, " px"), default=64, help="crop size in pixels (a multiple of 16)")
    tm.add_argument("--lr", type=float_in(0, 1, " (a learning rate)", low_open=True), default=1e-3,
                    help="peak learning rate (one-cycle schedule)")
    tm.add_argument("--seed", type=SEED, default=0, help="training seed")
    tm.add_argument("--device", default="auto", help="auto (GPU when present), cpu, cuda")
    tm.add_argument("--split", default="train_pbr", help="split folder")
    tm.add_argument("--variants", type=lambda s: s.split(","), default=["marker", "markeraug"],
                    help="marker twins learned from")
    tm.add_argument("--reach", type=int_in(1, 256, " px"), help="pixels beyond M8 the remover may change (default 16; shadows)")
    tm.add_argument("--threads", type=int_in(0, 1024, " (0: all cores)"), default=0,
                    help="CPU threads for torch (0: all cores)")
    tm.add_argument("--workers", type=_auto_or(int_in(0, 64, " processes")), default="auto",
                    help="processes drawing the training crops ahead of the network (0: none; auto: up to 8 for "
                    "a GPU, on a CPU the cores --threads leaves); the weights are the same at any count")
    tm.add_argument("--widths", type=_int_list(1, 1024, "U-Net widths"),
                    help="the U-Net's four level widths, e.g. 32,48,64,96 (default: 24,32,48,64)")
    _progress(tm)


def cmd_bench_pose(a) -> int:
    from .pose.bench import run_pose_bench
    run_pose_bench(a.dataset, a.out, a.epochs, a.regress_epochs, a.seed, a.device, progress=not a.no_progress)
    print((Path(a.out) / "bench_pose.md").read_text())
    return 0


def _add_bench_pose(sub) -> None:
    bp = _command(sub, "bench-pose", "accuracy of the built-in estimators (gdr, regress, mean pose) on one variant",
                  "datagen bench-pose study/variants/I --out output/bench_pose --epochs 40", cmd_bench_pose)
    bp.add_argument("dataset", help="a BOP dataset with train_pbr/ and test/ (e.g. a study's variant I)")
    bp.add_argument("--out", required=True, help="report folder (runs, CSVs, bench_pose.md)")
    bp.add_argument("--epochs", type=EPOCHS, default=40, help="gdr training epochs")
    bp.add_argument("--regress-epochs", type=EPOCHS, help="regress training epochs (default: --epochs)")
    bp.add_argument("--seed", type=SEED, default=0, help="training seed")
    bp.add_argument("--device", default="auto", help="auto, cpu, cuda")
    _progress(bp)


def cmd_bench(a) -> int:
    from .bench import run_bench
    run_bench(Path(a.dataset), Path(a.out), quick=a.quick)
    print((Path(a.out) / "bench.md").read_text())
    return 0


def _add_bench(sub) -> None:
    b = _command(sub, "bench", "per-stage speed on a rendered dataset (JSON + markdown)",
                 "datagen bench output/default --out output/bench --quick", cmd_bench)
    b.add_argument("dataset", nargs="?", default="output/default", help="a rendered dataset")
    b.add_argument("--out", default="output/bench", help="report folder")
    b.add_argument("--quick", action="store_true", help="skip the measurements that render")


def _float_list(s: str) -> list[float]:
    try:
        return [float(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers like 0,2.5,5, got '{s}'") from None


def cmd_validate(a) -> int:
    from .bop.validate import validate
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
    from .export.layout import export_dataset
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
    from .variants import build_variants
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
    from .perturb import PAPER_GRID, perturb_dataset, perturb_grid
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


def cmd_train(a) -> int:
    from .pose.train import train
    rec = train(a.dataset, a.out, a.epochs, a.seed, a.device, a.batch, a.lr, a.init, progress=not a.no_progress,
                estimator=a.estimator, coords_cache=a.coords_cache, ema=a.ema)
    print(f"trained on {rec['instances']} instances, {len(rec['loss_history'])} epochs, final loss "
          f"{rec['loss_history'][-1]:.4f} ({rec['seconds']:.1f} s on {rec['device']}) -> {a.out}/model.pt")
    return 0


def _add_train(sub) -> None:
    tr = _command(sub, "train", "train the compact RGB pose estimator on a BOP dataset",
                  "datagen train output/variants/I --out runs/I --epochs 150", cmd_train)
    tr.add_argument("dataset", help="a BOP dataset with train_pbr/")
    tr.add_argument("--out", required=True, help="run folder (checkpoints, model.pt, run.json)")
    tr.add_argument("--epochs", type=EPOCHS, default=30, help="training epochs")
    tr.add_argument("--seed", type=SEED, default=0, help="training seed")
    tr.add_argument("--device", default="auto", help="auto (GPU when present), cpu, cuda")
    tr.add_argument("--batch", type=int_in(2, 4096, " crops (batch norm needs two)"), default=32, help="batch size")
    tr.add_argument("--lr", type=float_in(0, 1, " (AdamW learning rate)", low_open=True), default=1e-3,
                    help="learning rate")
    tr.add_argument("--ema", type=float_in(0, 1, " (a fraction of the run's steps)"), default=0.0,
                    help="model.pt is the moving average of the weights over this last fraction of the optimiser "
                         "steps; 0: the last weights (docs/pose-and-study.md has what the average measured)")
    tr.add_argument("--init", help="start from this run's weights (fine-tuning)")
    tr.add_argument("--estimator", default="gdr", choices=["gdr", "regress"],
                    help="gdr: dense coordinates + mask, then PnP (GDR-Net family); regress: direct pose regression")
    tr.add_argument("--coords-cache", help="folder for gdr's ray-cast coordinate targets, shareable between "
                    "variants with the same labels (default RUN/coords)")
    _progress(tr)


def cmd_predict(a) -> int:
    from .pose.train import predict
    n = predict(a.run, a.dataset, a.out, a.split, a.device, a.baseline, solver=a.solver,
                tta=False if a.no_tta else None)
    print(f"{n} poses -> {a.out}")
    return 0


def _add_predict(sub) -> None:
    pr = _command(sub, "predict", "poses for a split's targets as a BOP results CSV",
                  "datagen predict runs/I --dataset output/variants/I --split test --out results/I.csv", cmd_predict)
    pr.add_argument("run", help="a finished `datagen train` run folder")
    pr.add_argument("--dataset", required=True, help="BOP dataset to predict on")
    pr.add_argument("--split", default="test", help="split folder")
    pr.add_argument("--out", required=True, help="results CSV")
    pr.add_argument("--device", default="auto", help="auto, cpu, cuda")
    pr.add_argument("--baseline", choices=["mean"], help="mean: the training set's mean pose (a floor)")
    pr.add_argument("--solver", choices=["ransac", "head", "hybrid"],
                    help="gdr runs: pose from the maps by RANSAC-PnP, the learned Patch-PnP head, or PnP rotation "
                         "with the head's translation (default: the measured best, see docs/pose-and-study.md)")
    pr.add_argument("--no-tta", action="store_true",
                    help="gdr runs: one crop per box (default: the head's pose averaged over 9 shifted/scaled crops)")


def cmd_evaluate(a) -> int:
    from .pose.evaluate import evaluate_files, markdown
    res = evaluate_files(a.dataset, a.split, a.results, Path(a.out) if a.out else None, a.symmetric)
    print(markdown(res, f"Evaluation of {a.results}"))
    return 0


def _add_evaluate(sub) -> None:
    ev = _command(sub, "evaluate", "ADD / ADD-S / ADD-(S) / AUC of a BOP results CSV",
                  "datagen evaluate --dataset output/variants/I --split test --results results/I.csv", cmd_evaluate)
    ev.add_argument("--dataset", required=True, help="BOP dataset with the ground truth")
    ev.add_argument("--split", default="test", help="split folder")
    ev.add_argument("--results", required=True, help="BOP results CSV (ours, GDR-Net's, ZebraPose's)")
    ev.add_argument("--out", help="write OUT.json and OUT.md")
    ev.add_argument("--symmetric", type=int_in(0, MAX_IDS - 1, " (an obj_id)"), action="append",
                    help="treat this obj_id as symmetric (override)")


def cmd_real_test(a) -> int:
    from .pose.realcompare import parse_runs, run_real_test
    s = run_real_test(parse_runs(a.run), a.real, a.out, a.device, floor=not a.no_floor)
    print((Path(a.out) / "real_test.md").read_text())
    print(f"{s['instances']} instances of {s['images']} real images -> {Path(a.out) / 'real_test.json'}")
    return 0


def _add_real_test(sub) -> None:
    rt = _command(sub, "real-test", "trained runs side by side on a real BOP test split: per-object ADD-(S) and AUCs, "
                  "the mean-pose floor, paired CIs",
                  "datagen real-test --real /data/lmo:test --run realistic=runs/realistic --run randomised=runs/randomised "
                  "--out output/real_lmo", cmd_real_test)
    rt.add_argument("--real", required=True, metavar="DIR[:SPLIT]", help="a real BOP dataset (models/, the split with "
                    "rgb/, scene_gt.json, scene_camera.json, scene_gt_info.json; no depth needed); SPLIT defaults to test")
    rt.add_argument("--run", action="append", required=True, metavar="LABEL=RUN",
                    help="a finished `datagen train` run; repeat for other training sets (the same label again: "
                         "another seed of that training set)")
    rt.add_argument("--out", required=True, help="folder for view/, results/, real_test.json and real_test.md")
    rt.add_argument("--device", default="auto", help="auto, cpu, cuda")
    rt.add_argument("--no-floor", action="store_true", help="leave out the first run's training mean pose")


def cmd_bop_toolkit(a) -> int:
    from .bop.toolkit import run_toolkit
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


def cmd_study(a) -> int:
    from .study import run_study
    external = []
    for spec in a.external or []:
        head, sep, csv = spec.partition("=")
        label, sep2, variant = head.partition(":")
        if not (sep and sep2 and label and variant and csv):
            raise DatagenError(f"--external '{spec}': write TRAINER:VARIANT=RESULTS.csv, e.g. gdrnet:III=gdrn_III-test.csv")
        external.append((label, variant, csv))
    res = run_study(a.recipe, a.out, a.scale, a.seeds, a.device, progress=not a.no_progress, external=external,
                    estimator=a.estimator, prepare_only=a.prepare_only, twins=a.twins, jobs=a.jobs,
                    real_tests=a.real_test, removers=a.compare_remover)
    if a.prepare_only:  # no report: the datasets are the result
        for name, path in res["datasets"].items():
            print(f"{name}: {path}")
        return 0
    print((Path(a.out) / "report.md").read_text())
    print(f"report: {Path(a.out) / 'report.md'}")
    return 0


def _add_study(sub) -> None:
    st = _command(sub, "study", "the whole marker study: render, variants, noise, train, evaluate, report",
                  "datagen study blender_scenes/default.yaml --out study --scale small", cmd_study)
    st.add_argument("recipe", help="recipe YAML")
    st.add_argument("--out", required=True, help="study folder (render/, variants/, runs/, report.md)")
    st.add_argument("--scale", default="tiny", help="tiny (tests, minutes), small (a CPU afternoon), medium (small's "
                                                    "data with 5 seeds: a CPU night; grows a small study in place), "
                                                    "paper (GPU)")
    st.add_argument("--seeds", type=int, help="training seeds per dataset (default: tiny 1, small 3, medium 5, paper 3)")
    st.add_argument("--estimator", default="gdr", choices=["gdr", "regress"], help="the built-in estimator to train")
    st.add_argument("--prepare-only", action="store_true",
                    help="render, build the variants and the noise grid, then stop (no training)")
    st.add_argument("--device", default="auto", help="auto, cpu, cuda (rendering and training), or a Cycles GPU "
                    "type (optix, hip, oneapi, metal) for rendering with training on auto")
    st.add_argument("--twins", choices=["influence", "full"], help="marker twins rendered only where their markers "
                   "can change the image, or in full (default: render.twins, influence)")
    st.add_argument("--jobs", type=int, help="models trained at once, each with cores / jobs threads (default: 2 "
                    "on a CPU with 2 or more cores, 1 on a GPU)")
    st.add_argument("--real-test", action="append", metavar="DIR[:SPLIT]",
                    help="also test every model of I-V on a real BOP test split (e.g. YCB-V's test; objects matched "
                         "by names.json or geometry, boxes from its scene_gt_info); repeatable; SPLIT defaults to test")
    st.add_argument("--compare-remover", action="append", metavar="BACKEND",
                    help="also build III with this inpainting backend (e.g. fsr; III itself is learned) as III-BACKEND, train on it and "
                         "compare it with III and I (paired CIs); repeatable")
    st.add_argument("--external", action="append", metavar="TRAINER:VARIANT=CSV",
                    help="an external trainer's BOP results CSV on the markerless test split, reported beside ours")
    _progress(st)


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
    _add_bop_toolkit(sub)
    from .capture import add_parser as add_capture
    add_capture(sub, _command)
    _add_sheet_materials(sub)
    _add_image_stats(sub)
    _add_objects(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    from . import interrupt
    interrupt.install()  # before any library starts threads: SIGINT goes to one waiting thread
    try:
        args = build_parser().parse_args(argv)
        logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO,
                            format="%(levelname)s %(name)s: %(message)s", stream=sys.stderr)
        return args.func(args)
    except DatagenError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except FileNotFoundError as e:  # a file removed under a running command
        print(f"error: {e.filename or 'a file'}: not found (removed while datagen ran?); rerun the same command",
              file=sys.stderr)
        return 2
    except OSError as e:  # the environment, not the input: a full disk, a file made unwritable
        from .links import WRITE_ERRNOS
        # a full disk names the file being written: a copy's or link's destination, not its source
        where = (e.filename2 if e.errno in WRITE_ERRNOS and e.filename2 else e.filename) or "output"
        print(f"error: {where}: {e.strerror or e}; fix it (free space, permissions) and rerun the same command "
              f"to resume: finished work is kept", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        interrupt.exit_now()  # this run's finally blocks ran; Python's own teardown (seconds with torch) is skipped


if __name__ == "__main__":
    sys.exit(main())
