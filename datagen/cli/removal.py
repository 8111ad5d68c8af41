"""The marker commands: `masks`, `inpaint`, `fidelity` and `train-remover`."""
from __future__ import annotations

import sys
from pathlib import Path

from ..guard import float_in, int_in
from .args import SEED, IMAGES, _command, _progress, _int_list, _auto_or


def cmd_masks(a) -> int:
    from ..markers.stage import make_masks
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
    from ..inpaint.driver import inpaint_dataset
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
    from ..inpaint.backends import BACKENDS
    from ..inpaint.driver import DEFAULT_BACKEND, DEFAULT_MODE
    from ..inpaint.passes import MODES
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
    from ..inpaint.fidelity import fidelity_report
    rep = fidelity_report(dataset, out, split, variant, backends, max_images, lama_weights, device,
                          remover=remover)
    print((Path(out) / "fidelity.md").read_text())
    print(f"report: {Path(out) / 'fidelity.json'}, {Path(out) / 'fidelity.md'}, {Path(out) / 'fidelity_sheet.png'}")
    return rep


def cmd_fidelity(a) -> int:
    from ..inpaint.learned import DEFAULT_MODEL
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
    from ..inpaint.remover_train import train_remover
    n = train_remover(a.dataset, a.out, a.steps, a.batch, a.crop, a.lr, a.seed, a.device, a.split, a.variants,
                      a.reach, a.threads, progress=not a.no_progress, widths=a.widths,
                      workers=a.workers)
    print(f"train-remover: {n['pairs']} twin pairs ({', '.join(n['variants'])}) of {', '.join(a.dataset)}, {n['steps']} steps "
          f"on {n['device']} in {n['seconds']:.0f} s ({n['loader_workers']} crop worker(s)); PSNR on 64 check crops (support): raw "
          f"{n['check_crops_psnr_raw']:.2f} dB -> {n['check_crops_psnr_model']:.2f} dB -> {a.out}")
    return 0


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
