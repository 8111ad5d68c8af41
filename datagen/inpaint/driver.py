"""`datagen inpaint`: one driver for every backend; inputs are read, never written.

Pass 1 inpaints the variant's images with the smaller dilated mask (M4 by default), pass 2 works on
the pass-1 result with the larger one (M8), as the chosen mode says. Output goes to a new image
folder per scene (default `rgb_inpaint/`), written to a temporary folder and renamed when whole;
`inpaint.json` at the dataset root records the settings.
"""
from __future__ import annotations

import os
import shutil
import sys
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path

from ..bop.dataset import BopDataset, image_folder, mask_folders, open_dataset
from ..bop.reader import camera_K, find_image
from ..errors import DatagenError
from ..fileio import image_size, read_image, read_record_json, record_scope, write_record_json, write_image_atomic
from ..guard import BOP_NAMES, check_name, clean_stale, fingerprint, is_current, output_lock, publish_dir, read_record
from ..markers.stage import load_masks_record, scene_masks_current
from .albedo import AlbedoModels, read_albedo, uses_albedo
from .backends import get_backend, is_remover, read_regions
from .passes import MODES, REMOVER_MODE, run_passes

# The learned remover with its shipped model: closest to the markerless twin of all backends, and the
# only one that beat leaving the markers in on every measurement (docs/removal.md, "Why learned is the default": tiny at
# 320x240 inside M8, raw 18.9 dB, fsr/feather 22.7, learned 26.0; the run of the same recipe had
# fsr/feather below raw). The classical backends' second pass is the feathered one, which beats the
# paper's; a remover runs its own ('joint') mode.
DEFAULT_BACKEND = "learned"
DEFAULT_MODE = "feather"
# The default until the learned remover replaced it: folders made with it are kept on a rerun that names
# no backend (resolve_backend), never silently redone or refused.
OLD_DEFAULT_BACKEND = "fsr"


def mask_pair(record: dict) -> tuple[str, str]:
    """The folders of the two dilated masks (the two smallest non-zero dilations recorded)."""
    d = [n for n in record["dilations"] if n > 0]
    if len(d) < 2:
        raise DatagenError(f"masks.json: {record['split']}/{record['variant']} has dilations {record['dilations']}; "
                           f"two-pass inpainting needs two (e.g. --dilations 4,8)")
    return f"mask_{record['variant']}_d{d[0]}", f"mask_{record['variant']}_d{d[1]}"


def remover_reads(path: Path) -> tuple[bool, bool]:
    """Whether the remover model file reads the object regions (`mask_visib/`: version 2 and 3 models do)
    and the model-albedo prior (`models/`, scene_gt and scene_camera: version 3)."""
    from .learned import load_remover, uses_regions
    cfg = load_remover(path, "cpu")[1]
    return uses_regions(cfg), uses_albedo(cfg)


STAGE = "inpaint"
INPUT_FOLDERS = ("rgb", "rgb_marker*", "depth*", "mask*", "scene*", *BOP_NAMES)


def plan_inpaint(dataset: Path | BopDataset, split: str, variant: str, with_m0: bool = False,
                 masks: dict | None = None):
    """Every image with its mask files (M4, M8, and M0 when `with_m0`: a remover's input), checked.
    `masks`: the masks.json entry the caller has just read under the dataset's lock (else read here)."""
    ds = open_dataset(dataset)
    dataset = ds.root
    rec = masks if masks is not None else load_masks_record(dataset, split, variant)
    if "options" not in rec:
        raise DatagenError(f"{Path(dataset) / 'masks.json'}: the masks of {split}/{variant} were made by an older "
                           f"datagen; rerun `datagen masks {dataset} --variant {variant}`")
    f4, f8 = mask_pair(rec)
    f0 = rec["folders"][0]  # mask_<variant>_proj
    jobs = []
    for sd in ds.scenes(split):
        for f in (f0, f4, f8) if with_m0 else (f4, f8):
            if not scene_masks_current(sd, [f], rec["options"]):
                raise DatagenError(f"{sd / f}: not the masks `datagen masks` made with the settings masks.json "
                                   f"records (interrupted, or changed since); rerun `datagen masks` to remake them")
        for im in ds.image_ids(sd):
            img = find_image(sd, image_folder(sd, variant), im)
            if img is None:
                raise DatagenError(f"{sd / image_folder(sd, variant)}: image {im:06d} missing")
            m0, m4, m8 = sd / f0 / f"{im:06d}.png", sd / f4 / f"{im:06d}.png", sd / f8 / f"{im:06d}.png"
            for m in (m0, m4, m8) if with_m0 else (m4, m8):
                if not m.is_file():
                    raise DatagenError(f"{m}: mask missing; re-run `datagen masks`")
            jobs.append((sd, im, img, m4, m8, m0 if with_m0 else None))
    return rec, jobs


def _inputs(ds: BopDataset, sd: Path, options: dict) -> str:
    """The identity of the scene's input images and of the mask folders (rewritten masks change it), and
    of the object masks a remover reads (`mask_visib/`, where the scene has them) and, for the albedo
    prior, of the models and the labels it casts them with."""
    regions = [sd / "mask_visib"] if options.get("regions") and (sd / "mask_visib").is_dir() else []
    if options.get("albedo"):
        regions += [sd.parent.parent / "models", sd / "scene_gt.json", sd / "scene_camera.json"]
    return ds.fingerprint(sd / image_folder(sd, options["variant"]), *(sd / f for f in options["masks"]), *regions)


def inpaint_options(dataset: Path | BopDataset, split: str, variant: str, backend: str, mode: str,
                    lama_weights: str | None, remover: str | Path | None = None,
                    mask_options: dict | None = None) -> dict:
    """The options an inpainted folder is made with (compared on every rerun). `remover`: the learned
    backend's model file (its path and content are part of the options); removers record mode 'joint'
    and read M0 too. `mask_options`: those of masks still to be made, or of the masks just planned
    (default: the masks masks.json records)."""
    ds = open_dataset(dataset)
    rec = mask_options or load_masks_record(ds.root, split, variant).get("options")
    scenes = ds.scenes(split)
    opts = {"split": split, "variant": variant, "backend": backend, "mode": mode,
            "image_folder": image_folder(scenes[0], variant) if scenes else f"rgb_{variant}",
            "masks": list(mask_pair(rec)), "mask_options": rec,
            "lama_weights": str(Path(lama_weights).resolve()) if backend == "lama" and lama_weights else None,
            "lama_weights_file": fingerprint(Path(lama_weights)) if backend == "lama" and lama_weights else None}
    if remover is not None:
        opts.update(mode=REMOVER_MODE, masks=[mask_folders(variant, rec["dilations"])[0], *opts["masks"]],
                    remover=str(Path(remover).resolve()), remover_file=fingerprint(Path(remover)))
        regions, albedo = remover_reads(Path(remover))
        if regions:
            opts["regions"] = "mask_visib"
        if albedo:
            opts["albedo"] = "models"
    return opts


def check_inpaint_folders(dataset: Path | BopDataset, split: str, name: str) -> None:
    """Never overwrite a folder this stage did not write: refused before anything is written."""
    ds = open_dataset(dataset)
    path = ds.root / "inpaint.json"
    made_here = path.is_file() and f"{split}/{name}" in read_record_json(path)
    for sd in ds.scenes(split):
        p = sd / name
        r = read_record(p) if p.exists() else None
        if p.exists() and not ((r or {}).get("stage") == STAGE or (r is None and made_here)):
            raise DatagenError(f"{p}: exists and was not written by `datagen inpaint`; it is never overwritten: "
                               f"choose another --name")


def classical_backend(options: dict | None) -> tuple[str, str] | None:
    """The backend and mode recorded inpainting `options` name, where that backend takes no model or
    weights file (those a rerun cannot know without the file)."""
    o = options or {}
    if o.get("backend") in (None, "learned", "lama"):
        return None
    return o["backend"], o.get("mode", DEFAULT_MODE)


def recorded_backend(dataset: Path, split: str, name: str) -> tuple[str, str] | None:
    """`classical_backend` of what inpaint.json records for `split/name`."""
    path = Path(dataset) / "inpaint.json"
    return classical_backend(((read_record_json(path) if path.is_file() else {}).get(f"{split}/{name}") or {}).get("options"))


def resolve_backend(prev: tuple[str, str] | None, backend: str | None, mode: str | None,
                    where: str) -> tuple[str, str, str | None]:
    """The backend and mode to run, and a note for the user. Given ones win; with none given, a folder
    made with another backend (`prev`, e.g. fsr, the default before the learned remover) keeps it, so a
    rerun without options resumes it instead of silently redoing it; otherwise the defaults."""
    if backend is None and prev is not None and prev[0] != DEFAULT_BACKEND:
        b, m = prev[0], mode or prev[1]
        return b, m, (f"{where}: made with {b} ({m}), kept: a run that names no backend keeps the one a folder was "
                      f"made with; the default is now {DEFAULT_BACKEND} (docs/removal.md, \"The default backend\"); pass --backend "
                      f"{DEFAULT_BACKEND} to redo it with the default")
    backend = backend or DEFAULT_BACKEND
    if backend == "learned":
        if mode not in (None, REMOVER_MODE):
            raise DatagenError(f"--mode {mode}: the learned remover takes M0, M4 and M8 in one pass of its own "
                               f"('{REMOVER_MODE}'); the second-pass modes {list(MODES)} are the classical backends' "
                               f"(e.g. --backend fsr --mode {mode})")
        return backend, REMOVER_MODE, None
    if mode == REMOVER_MODE:
        raise DatagenError(f"--mode {mode}: the learned remover's one pass; {backend} fills holes in one of "
                           f"{list(MODES)}")
    return backend, mode or DEFAULT_MODE, None


@record_scope()
def inpaint_dataset(dataset: str | Path | BopDataset, split: str = "train_pbr", variant: str = "marker",
                    backend: str | None = None, name: str = "rgb_inpaint", mode: str | None = None,
                    lama_weights: str | None = None, device: str = "auto", progress: bool = True,
                    remover: str | Path | None = None, workers: int | None = None,
                    threads: int | None = None) -> dict:
    """Inpaint every image of the variant. Scenes already inpainted with the same options and inputs are
    kept (a rerun resumes); scenes made with other options are redone; `inpaint.json` records the
    settings when every scene is done. `backend` None: the default (learned), or the backend the folder
    was made with (resolve_backend); the record's 'note' says when that happened. The learned backend
    uses `remover` (default: the shipped model).
    `workers` > 1 inpaints that many scenes at once in spawned processes (0: one per core; None:
    `auto_workers`); each process removes images on `threads` threads (None: `image_threads`). Every
    image is removed alone, so the output is the same byte for byte at any count.
    `dataset`: a folder, or the BopDataset handle a caller has open on it (its scenes and labels)."""
    started = time.perf_counter()
    ds = open_dataset(dataset)
    dataset = ds.root
    check_name(split, "--split")
    check_name(variant, "--variant")
    check_name(name, "--name", reserved=INPUT_FOLDERS)
    if mode is not None and mode not in (*MODES, REMOVER_MODE):
        raise DatagenError(f"--mode must be one of {list(MODES)}, got '{mode}'")
    ds.check_root()
    backend, mode, note = resolve_backend(recorded_backend(dataset, split, name), backend, mode,
                                          f"{dataset / split}/*/{name}/")
    fn = get_backend(backend, lama_weights=lama_weights, remover=remover, device=device)
    if is_remover(fn):
        remover, mode = fn.path, REMOVER_MODE
    if workers is not None and workers < 0:
        raise DatagenError(f"--workers must be 0 (one per core) or more, got {workers}")
    if workers == 0:
        workers = os.cpu_count() or 1
    if threads is not None and threads < 1:
        raise DatagenError(f"--threads must be 1 or more, got {threads}")
    with output_lock(dataset):  # masks.json read under the lock: no other writer is changing it
        masks = None
        if is_remover(fn):
            masks = load_masks_record(dataset, split, variant)
            fn.check_masks(masks["dilations"], masks["element"], dataset / "masks.json")
        rec = _inpaint_locked(ds, split, variant, backend, name, mode, lama_weights, fn, progress,
                              remover if is_remover(fn) else None, device, workers, masks, started, threads)
    return dict(rec, note=note) if note else rec


@contextmanager
def one_thread_each():
    """OpenCV's and torch's own thread pools at one thread while image threads run (each image thread is
    a core's work: nested pools would oversubscribe), restored after."""
    import cv2
    torch = sys.modules.get("torch")  # the torch backends imported it; the others need not
    before = cv2.getNumThreads(), torch.get_num_threads() if torch else None
    cv2.setNumThreads(1)
    if torch:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(before[0])
        if torch:
            torch.set_num_threads(before[1])


_WORKER: dict = {}  # in a worker process: the backend it built and the dataset's models


# A worker process costs its start-up (torch's import, the model, the textures), and one process's two
# image threads keep two cores busy (OpenCV and torch release the GIL): on 1000 images of 640x480 on 2
# cores, one process of two threads took 45.6 s and two processes of one 48.4 s (docs/removal.md,
# "datagen inpaint end to end"). So a process is started per two cores, and only for IMAGES_PER_WORKER
# images or more.
IMAGES_PER_WORKER = 100
THREADS_PER_WORKER = 2


def auto_workers(scenes: int, images: int) -> int:
    """Processes for `scenes` still to inpaint holding `images`: one per THREADS_PER_WORKER cores, no more
    than the scenes, and one per IMAGES_PER_WORKER images."""
    cores = os.cpu_count() or 1
    return max(1, min(cores // THREADS_PER_WORKER, scenes, images // IMAGES_PER_WORKER))


def _worker_init(parent: int, backend: str, lama_weights, remover, device: str, dataset: Path, albedo: bool) -> None:
    import cv2

    from .. import interrupt
    interrupt.worker_init(parent)
    cv2.setNumThreads(1)
    _WORKER["fn"] = get_backend(backend, lama_weights=lama_weights, remover=remover, device=device)
    if "torch" in sys.modules:  # the torch backends (lama, learned) imported it; the others need not
        sys.modules["torch"].set_num_threads(1)
    _WORKER["models"] = AlbedoModels(dataset / "models") if albedo else None


def _worker_scene(sd: Path, sj: list, name: str, options: dict, inputs: str, mode: str, threads: int) -> dict:
    [(_, sec)] = _inpaint_scenes([(sd, sj, inputs)], name, options, _WORKER["fn"], mode, _WORKER["models"], threads)
    return sec


PARTS = ("read", "prior", "remove", "write")  # where an inpainted image's time goes
PNG_LEVEL = 1  # PNGs fpng cannot write (not 8-bit RGB): zlib level 1 (35 % less encoding time than 3)
FAST_PNG = True  # inpainted 8-bit RGB PNGs through fpng (fileio.encode_image): 2.6 ms against 29 ms


MAX_THREADS = 4  # image threads per process: measured to 2 (3 on 2 cores was slower); more would meet the GIL


def image_threads(workers: int) -> int:
    """Threads removing images at once in each of `workers` processes: the cores each has, at most
    MAX_THREADS. OpenCV and torch release the GIL, so two threads in one process use two cores without a
    second process's start-up (torch's import, about 2 s)."""
    return max(1, min(MAX_THREADS, (os.cpu_count() or 1) // max(1, workers)))


def _inpaint_image(job, options: dict, fn, mode: str, models, gt: dict, cams: dict, tmp: Path) -> dict:
    """One image: read, prior, removal, written into the scene's temporary folder; seconds per part."""
    sd, im, img_p, m4_p, m8_p, m0_p = job
    t0 = time.perf_counter()
    img = read_image(img_p)
    m4 = read_image(m4_p, unchanged=True) > 0
    m8 = read_image(m8_p, unchanged=True) > 0
    m0 = read_image(m0_p, unchanged=True) > 0 if m0_p else None
    regions = read_regions(sd, im, len(gt.get(str(im), []))) if options.get("regions") else None
    if regions is not None and regions.shape != m8.shape:
        raise DatagenError(f"{sd / 'mask_visib'}: masks of image {im:06d} are {regions.shape[1]}x"
                           f"{regions.shape[0]}, but {img_p} is {img.shape[1]}x{img.shape[0]}")
    t1 = time.perf_counter()
    albedo = None
    if options.get("albedo") and m0 is not None:  # None without regions
        K, _ = camera_K(cams, str(im), sd / "scene_camera.json")
        albedo = read_albedo(models, gt.get(str(im), []), K, regions, m0, fn.albedo_margin(m0),
                             where=f"{sd / 'scene_gt.json'}: image {im}")
    t2 = time.perf_counter()
    _, out = run_passes(img, m4, m8, fn, mode, m0, regions, albedo)
    t3 = time.perf_counter()
    write_image_atomic(tmp / f"{im:06d}{img_p.suffix}", out, png_level=PNG_LEVEL, fast_png=FAST_PNG)
    return dict(zip(PARTS, (t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t3)))


def _inpaint_scenes(todo: list, name: str, options: dict, fn, mode: str, models, threads: int,
                    ds: BopDataset | None = None):
    """Each scene's images into a temporary folder, published whole as `sd/name`; yields (scene, seconds
    spent on each of PARTS: reading images, masks and labels; the albedo prior; removal; writing) as each
    scene is published. Images run on `threads` threads, streamed across scenes so no thread idles at a
    scene's end; at most a few images per thread are in flight (memory stays bounded). `ds`: the handle
    the labels come from (a worker process opens its own)."""
    ds = ds if ds is not None else open_dataset(todo[0][0].parent.parent)
    pool = ThreadPoolExecutor(threads)
    pending: deque = deque()  # (scene, future), in submission order
    open_tmp: dict[Path, Path] = {}
    left: dict[Path, int] = {}
    secs: dict[Path, dict] = {}
    inputs_of = {sd: inputs for sd, _, inputs in todo}

    def finish_oldest():
        sd, fut = pending.popleft()
        for k, v in fut.result().items():  # an image's error raises here, before its scene is published
            secs[sd][k] += v
        left[sd] -= 1
        if left[sd] == 0:
            t0 = time.perf_counter()
            publish_dir(open_tmp.pop(sd), sd / name, {"stage": STAGE, "options": options, "inputs": inputs_of[sd]})
            secs[sd]["write"] += time.perf_counter() - t0
            return sd, secs.pop(sd)
        return None

    try:
        for sd, sj, _ in todo:
            t0 = time.perf_counter()
            gt = ds.gt(sd) if options.get("regions") else {}
            cams = ds.camera(sd) if options.get("albedo") else {}
            tmp = sd / f".{name}.tmp_{os.getpid()}"
            shutil.rmtree(tmp, ignore_errors=True)
            tmp.mkdir()
            open_tmp[sd], left[sd] = tmp, len(sj)
            secs[sd] = dict.fromkeys(PARTS, 0.0)
            secs[sd]["read"] += time.perf_counter() - t0
            for job in sj:  # every scene planned has images (plan_inpaint's jobs)
                pending.append((sd, pool.submit(_inpaint_image, job, options, fn, mode, models, gt, cams, tmp)))
                while len(pending) > 3 * threads:
                    done = finish_oldest()
                    if done:
                        yield done
        while pending:
            done = finish_oldest()
            if done:
                yield done
    finally:
        pool.shutdown(wait=True, cancel_futures=True)  # the images not started are cancelled
        for tmp in open_tmp.values():
            shutil.rmtree(tmp, ignore_errors=True)


def _inpaint_locked(ds, split, variant, backend, name, mode, lama_weights, fn, progress, remover, device,
                    workers, masks=None, started: float | None = None, threads: int | None = None) -> dict:
    dataset = ds.root
    clean_stale(dataset, (".*.tmp", f"{split}/*/.{name}.tmp_*", f"{split}/*/.{name}.old_*",
                          f"{split}/*/.*.datagen.json.*.tmp"))
    rec, jobs = plan_inpaint(ds, split, variant, with_m0=remover is not None, masks=masks)
    options = inpaint_options(ds, split, variant, backend, mode, lama_weights, remover, mask_options=rec["options"])
    path = dataset / "inpaint.json"
    existing = read_record_json(path) if path.is_file() else {}
    key = f"{split}/{name}"
    by_scene: dict[Path, list] = {}
    for j in jobs:
        by_scene.setdefault(j[0], []).append(j)
    check_inpaint_folders(ds, split, name)
    # sizes checked before any output exists
    for sd, im, img_p, m4_p, m8_p, m0_p in jobs:
        w, h = image_size(img_p)
        for m_p in (m4_p, m8_p) + ((m0_p,) if m0_p else ()):
            mw, mh = image_size(m_p)
            if (mw, mh) != (w, h):
                raise DatagenError(f"{m_p}: mask is {mw}x{mh} but {img_p} is {w}x{h}")
    prev = (existing.get(key) or {}).get("options")
    # what a rerun changes: e.g. the remover's model file (a newer datagen ships a retrained one)
    changed = sorted(k for k in set(prev) | set(options) if prev.get(k) != options.get(k)) if prev else []
    if prev != options or not existing[key].get("complete"):
        existing[key] = {"name": name, "options": options, "complete": False}
        write_record_json(path, existing)
    from tqdm import tqdm
    t0 = time.perf_counter()
    made = 0
    parts = dict.fromkeys(PARTS, 0.0)
    todo = [(sd, sj, _inputs(ds, sd, options)) for sd, sj in by_scene.items()]
    todo = [(sd, sj, inputs) for sd, sj, inputs in todo if not is_current(sd / name, STAGE, options, inputs)]
    bar = tqdm(total=len(by_scene), initial=len(by_scene) - len(todo), desc=f"inpaint {backend}", unit="scene",
               disable=not progress, file=sys.stderr)
    if workers is None:
        workers = auto_workers(len(todo), sum(len(sj) for _, sj, _ in todo))
    workers = 1 if workers <= 1 or len(todo) <= 1 else min(workers, len(todo))  # the processes that run
    threads = threads or image_threads(workers)
    if workers == 1:
        models = AlbedoModels(Path(dataset) / "models") if options.get("albedo") else None
        with one_thread_each():
            for _, sec in _inpaint_scenes(todo, name, options, fn, mode, models, threads, ds):
                for k, v in sec.items():
                    parts[k] += v
                made += 1
                bar.update()
    else:
        from concurrent.futures import ProcessPoolExecutor, as_completed

        from .. import interrupt
        init = (os.getpid(), backend, lama_weights, remover, device, Path(dataset), bool(options.get("albedo")))
        with interrupt.hard(), ProcessPoolExecutor(max_workers=workers,
                                                   mp_context=interrupt.spawn_context(),
                                                   initializer=_worker_init, initargs=init) as pool:
            futs = [pool.submit(_worker_scene, sd, sj, name, options, inputs, mode, threads) for sd, sj, inputs in todo]
            try:
                for f in as_completed(futs):
                    for k, v in f.result().items():
                        parts[k] += v
                    made += 1
                    bar.update()
            except BaseException:
                pool.shutdown(wait=False, cancel_futures=True)
                raise
    bar.close()
    seconds = time.perf_counter() - t0
    record = {"name": name, "split": split, "variant": variant, "backend": backend, "mode": mode,
              "masks": options["masks"], "dilations": rec["dilations"], "element": rec["element"],
              "images": len(jobs), "seconds": round(seconds, 3), "scenes_made": made, "workers": workers,
              "threads": threads,
              # the call's wall time: the model's loading (torch's import), planning and fingerprinting too
              "wall_seconds": round(time.perf_counter() - (started if started is not None else t0), 3),
              "images_made": sum(len(sj) for _, sj, _ in todo),
              # seconds per image made by part, summed over the worker processes (their wall time is `seconds`)
              "seconds_per_image": {k: round(v / max(1, sum(len(sj) for _, sj, _ in todo)), 5) for k, v in parts.items()},
              "lama_weights": str(lama_weights) if backend == "lama" else None,
              "remover": str(remover) if remover is not None else None,
              "options": options, "complete": True,
              "redone_because": changed if made else []}  # options that differ from the folder's last run
    existing = read_record_json(path) if path.is_file() else {}
    existing[key] = record
    write_record_json(path, existing)
    return record
