"""The commands that make the inputs: `render`, `sheet-materials`, `image-stats` and `objects`."""
from __future__ import annotations

from pathlib import Path

from ..errors import DatagenError
from ..guard import MAX_IDS, check_out, int_in, output_lock
from .args import SEED, _command, _progress, _resolution, _shard, _size_in, _int_list


def cmd_render(a) -> int:
    from ..render.runner import render_dataset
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


def cmd_sheet_materials(a) -> int:
    from .. import appearance
    from ..guard import check_own_files, check_out, record_own_files
    from ..render.sheet import render_sheet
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
    from ..fileio import write_bytes_atomic, write_json_atomic
    from ..guard import check_out
    from ..imstats import summarise, table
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
    from ..objects import build_shipped_library, build_unseen_library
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
