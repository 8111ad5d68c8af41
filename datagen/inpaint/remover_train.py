"""`datagen train-remover`: the learned marker remover trained on a render's own twins.

Every marker image (`rgb_marker/`, `rgb_markeraug/`) has its markerless twin `rgb/`: an exact target,
shadows and reflections included. Masks are made here in memory exactly as `datagen masks` makes them
(projection, depth test, dilation), so no mask folders are needed and none are written.

Each step draws crops around random markers with the same augmentation applied to input and target:
rotation, flip and scale (M4 / M8 are re-dilated at the crop's scale, as at inference), colour (gain,
brightness, gamma), blur, sensor noise and JPEG, so the remover carries over to other recipes, cameras
and real captures. Half the crops also get markers cut from other pairs pasted at random points (the
twin is the exact target there too). The loss is the squared error of the blended output against the
twin over the support (the pixels the remover may change). Seeded and deterministic: the same dataset, settings and seed give the same
weights on the same machine.
"""
from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from ..bop.reader import camera_K, find_image, list_scenes, read_depth_mm
from ..errors import DatagenError
from ..fileio import read_image, read_json
from ..guard import check_idle
from ..markers.masks import dilate, project_markers
from ..markers.stage import depth_folder
from .albedo import MARGIN, AlbedoModels, read_albedo, uses_albedo
from .backends import read_regions
from .learned import (CHANNELS, DEFAULT_CONFIG, RemoverNet, load_remover, marker_radius, net_input, save_remover, support_weight,
                      uses_regions)

DEPTH_TOL_REL = 0.5  # `datagen masks`' default
# the share of training crops shown without object regions, as a capture without masks gives them
REGIONS_DROPPED = 0.25
# and of the others, without the albedo prior, as objects without a textured model give them
ALBEDO_DROPPED = 0.2
# the share of augmented crops given one or two more markers, cut from a render and pasted anywhere
PASTED = 0.5
CHECKPOINT_EVERY = 500  # steps; a killed training resumes from the last one (`.MODEL.ckpt` beside --out)

log = logging.getLogger("datagen.train_remover")


@dataclass
class Pair:
    marked: np.ndarray   # uint8 HxWx3
    plain: np.ndarray    # uint8 HxWx3, the markerless twin
    m0: np.ndarray       # bool HxW
    centres: np.ndarray  # (n, 2) x, y of the visible markers' pixels, to draw crops around
    regions: np.ndarray | None = None  # uint16 HxW, the visible objects (mask_visib/) as labels
    albedo: tuple[np.ndarray, np.ndarray] | None = None  # the visible targets' model albedo (sRGB, known)


def load_pairs(dataset: Path, split: str, variants: list[str], depth_tol_rel: float = DEPTH_TOL_REL,
               albedo: bool = False) -> list[Pair]:
    """Every (marker twin, markerless twin) pair with a visible marker, with its M0 (and with `albedo`, the
    model-albedo prior on every visible target pixel; a crop keeps it known near its markers only)."""
    models = AlbedoModels(dataset / "models") if albedo else None
    scenes = list_scenes(dataset / split)
    if not scenes:
        raise DatagenError(f"{dataset / split}: no scene folders; train-remover needs a datagen render")
    pairs = []
    for sd in scenes:
        for f in ("scene_markers.json", "scene_camera.json", "scene_gt.json"):
            if not (sd / f).is_file():
                raise DatagenError(f"{sd / f}: not found; train-remover needs a datagen render (marker twins "
                                   f"and their markerless rgb/)")
        cams, smark = read_json(sd / "scene_camera.json"), read_json(sd / "scene_markers.json")
        for v in variants:
            if not (sd / f"rgb_{v}").is_dir():
                raise DatagenError(f"{sd / f'rgb_{v}'}: not found; --variants names the marker twins to learn "
                                   f"from (a datagen render has rgb_marker/ and rgb_markeraug/)")
        gt = read_json(sd / "scene_gt.json")
        for im_key in sorted(gt, key=int):
            im = int(im_key)
            plain_p = find_image(sd, "rgb", im)
            if plain_p is None:
                raise DatagenError(f"{sd / 'rgb'}: image {im:06d} missing (the markerless twin is the target)")
            plain = read_image(plain_p)
            regions = read_regions(sd, im, len(gt[im_key]))
            if regions is None:
                raise DatagenError(f"{sd / 'mask_visib'}: the object masks of image {im:06d} are missing (the "
                                   f"remover learns object silhouettes from them); train-remover needs a datagen render")
            K, ds = camera_K(cams, im_key, sd / "scene_camera.json")
            # every visible target pixel's albedo, once a view: a crop's markers, pasted ones too, may lie anywhere
            full = (read_albedo(models, gt[im_key], K, regions, np.ones(plain.shape[:2], bool), 0,
                                f"{sd / 'scene_gt.json'}: image {im}") if models is not None else None)
            for v in variants:
                img_p, d_p = find_image(sd, f"rgb_{v}", im), find_image(sd, depth_folder(sd, v), im)
                if img_p is None or d_p is None:
                    raise DatagenError(f"{sd}: image or depth {im:06d} of the '{v}' twin missing")
                marked = read_image(img_p)
                if marked.shape != plain.shape:
                    raise DatagenError(f"{img_p}: {marked.shape[1]}x{marked.shape[0]}, but its twin {plain_p} is "
                                       f"{plain.shape[1]}x{plain.shape[0]}")
                lst = smark.get(im_key, {}).get(v, [])
                if not lst:
                    continue
                depth = read_depth_mm(d_p, ds)
                m0, _ = project_markers(K, np.array([m["center_cam"] for m in lst], float).reshape(-1, 3),
                                        [m["radius"] for m in lst], depth, ds, depth_tol_rel)
                ys, xs = np.nonzero(m0)
                if len(xs):
                    pairs.append(Pair(marked, plain, m0, np.stack([xs, ys], 1), regions, full))
    if not pairs:
        raise DatagenError(f"{dataset / split}: no image shows a marker; nothing to learn from")
    return pairs


def _affine(centre, scale, angle, flip, size):
    """Maps the source window around `centre` onto a size x size crop (rotated, scaled, maybe flipped)."""
    M = cv2.getRotationMatrix2D((float(centre[0]), float(centre[1])), angle, scale)
    M[:, 2] += size / 2.0 - np.asarray(centre, float)
    if flip:
        M[0] = -M[0]
        M[0, 2] += size - 1
    return M


def _augment_colour(a: np.ndarray, b: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """The same colour change, blur and noise on both images; JPEG of one quality on each."""
    gain = rng.uniform(0.8, 1.2, 3) * rng.uniform(0.7, 1.3)
    gamma = rng.uniform(0.8, 1.25)
    lut = [np.clip(255.0 * (np.arange(256) / 255.0 * g) ** gamma, 0, 255).astype(np.uint8) for g in gain]
    a = np.stack([cv2.LUT(a[..., c], lut[c]) for c in range(3)], -1)
    b = np.stack([cv2.LUT(b[..., c], lut[c]) for c in range(3)], -1)
    if rng.random() < 0.3:
        s = rng.uniform(0.3, 1.2)
        a, b = cv2.GaussianBlur(a, (0, 0), s), cv2.GaussianBlur(b, (0, 0), s)
    if rng.random() < 0.5:
        n = rng.normal(0.0, rng.uniform(0.5, 4.0), a.shape)
        a = np.clip(np.rint(a + n), 0, 255).astype(np.uint8)
        b = np.clip(np.rint(b + n), 0, 255).astype(np.uint8)
    if rng.random() < 0.3:
        q = [cv2.IMWRITE_JPEG_QUALITY, int(rng.integers(60, 96))]
        a = cv2.imdecode(cv2.imencode(".jpg", a, q)[1], cv2.IMREAD_UNCHANGED)
        b = cv2.imdecode(cv2.imencode(".jpg", b, q)[1], cv2.IMREAD_UNCHANGED)
    return a, b


def _paste_marker(a: np.ndarray, m0: np.ndarray, donor: Pair, rng, size: int) -> None:
    """One marker of `donor` (its M0 pixels as rendered, rotated, scaled and flipped) pasted in place at a
    random point of the crop `a`, and added to its M0. The crop's own twin is the exact target there, so
    the remover also learns markers where the recipes put none (distractors, walls, floors) and across
    more silhouettes than 158 pairs hold. Pasted markers cast no shadow."""
    c = donor.centres[rng.integers(len(donor.centres))]
    at = rng.uniform(6, size - 6, 2)
    M = _affine(c, float(np.exp(rng.uniform(np.log(0.6), np.log(1.6)))), rng.uniform(0, 360), rng.random() < 0.5, size)
    M[:, 2] += at - size / 2.0
    alpha = cv2.warpAffine(donor.m0.astype(np.float32), M, (size, size), flags=cv2.INTER_LINEAR)
    _, labels = cv2.connectedComponents((alpha > 0.5).astype(np.uint8), connectivity=4)
    lab = labels[int(at[1]), int(at[0])]
    if lab == 0:  # the point fell on a rim pixel: nothing of this marker is pasted
        return
    comp = labels == lab
    alpha *= dilate(comp, 1, "square")  # its anti-aliased rim, not the donor's other markers
    patch = cv2.warpAffine(donor.marked, M, (size, size), flags=cv2.INTER_LINEAR).astype(np.float32)
    a[:] = np.rint(a * (1.0 - alpha[..., None]) + patch * alpha[..., None]).astype(np.uint8)
    m0 |= comp


def sample_crop(p: Pair, cfg: dict, size: int, rng, augment: bool = True, donors: list[Pair] | None = None):
    """One training crop: net input [C, S, S], target RGB [3, S, S] in [0, 1], support weight [S, S]. A
    quarter of the augmented crops come without object regions, so the model also runs where none are known;
    half get markers of `donors` pasted (`_paste_marker`)."""
    c = p.centres[rng.integers(len(p.centres))] + rng.uniform(-size / 3, size / 3, 2)
    scale = float(np.exp(rng.uniform(np.log(0.6), np.log(1.6)))) if augment else 1.0
    M = _affine(c, scale, rng.uniform(0, 360) if augment else 0.0, augment and rng.random() < 0.5, size)
    warp = lambda im, interp: cv2.warpAffine(im, M, (size, size), flags=interp, borderMode=cv2.BORDER_REFLECT)
    a, b = warp(p.marked, cv2.INTER_LINEAR), warp(p.plain, cv2.INTER_LINEAR)
    m0 = warp(p.m0.astype(np.float32), cv2.INTER_LINEAR) > 0.5
    regions = warp(p.regions, cv2.INTER_NEAREST) if p.regions is not None and uses_regions(cfg) else None
    albedo = None
    if p.albedo is not None and uses_albedo(cfg):  # known where the whole interpolation footprint is
        albedo = (warp(p.albedo[0], cv2.INTER_LINEAR), warp(p.albedo[1].astype(np.float32), cv2.INTER_LINEAR) > 0.999)
    if augment:
        if donors and rng.random() < PASTED:
            for _ in range(int(rng.integers(1, 3))):
                _paste_marker(a, m0, donors[rng.integers(len(donors))], rng, size)
        a, b = _augment_colour(a, b, rng)
    if albedo is not None:  # known near the crop's markers only (pasted ones too), as inference casts it
        albedo = (albedo[0], albedo[1] & dilate(dilate(m0, 1, "square"), max(1, round(MARGIN * scale)), "square"))
    if augment:
        if rng.random() < REGIONS_DROPPED:
            regions = albedo = None  # a capture without masks has neither
        elif rng.random() < ALBEDO_DROPPED:
            albedo = None
    d4, d8 = cfg["dilations"]
    m4, m8 = dilate(m0, d4, cfg["element"]), dilate(m0, d8, cfg["element"])
    return (net_input(a, m0, m4, m8, regions, cfg["inputs"], albedo), np.ascontiguousarray(b.transpose(2, 0, 1), np.float32) / 255.0,
            support_weight(m8, cfg["reach"], cfg["feather"]))


def _batch(pairs, cfg, size, n, rng, augment=True):
    xs, ys, ws = zip(*(sample_crop(pairs[rng.integers(len(pairs))], cfg, size, rng, augment, pairs) for _ in range(n)))
    return torch.from_numpy(np.stack(xs)), torch.from_numpy(np.stack(ys)), torch.from_numpy(np.stack(ws))[:, None]


def _step_rng(seed: int, step: int):
    return np.random.default_rng(np.random.SeedSequence(seed, spawn_key=(step,)))


class _Steps(torch.utils.data.Dataset):
    """Step s's crops, drawn from their own seed: the same batches in the training process or in any
    number of loader workers, so `--workers` changes the speed and never the weights."""

    def __init__(self, pairs, cfg, crop, batch, seed):
        self.pairs, self.cfg, self.crop, self.batch, self.seed = pairs, cfg, crop, batch, seed

    def __getitem__(self, step):
        return _batch(self.pairs, self.cfg, self.crop, self.batch, _step_rng(self.seed, step))


def _loader_init(_worker_id) -> None:
    cv2.setNumThreads(1)  # a worker is one core's share; the training process has the others


def auto_loader_workers(dev: torch.device, threads: int) -> int:
    """Crop-drawing processes: for a GPU up to 8, one core kept for the training process; on a CPU the
    cores torch's `threads` leave (0: torch has them all, so none). On 2 cores, one thread and one
    worker run a step in 0.76x the time of one thread alone (the crops are over a third of it) and give
    the same weights; two torch threads are as fast but change the weights' last bits."""
    cores = os.cpu_count() or 1
    if dev.type != "cpu":
        return min(8, cores - 1)
    return max(0, min(8, cores - (threads or cores)))


def warmup_fraction(steps: int) -> float:
    """The one-cycle schedule's warm-up: 5 % of the steps, but at least 1.5 steps (torch divides by the
    warm-up's length, which 5 % of 20 steps makes 0)."""
    return 0.05 if steps >= 30 else min(0.75, 1.5 / steps)


WORKER_BASE_BYTES = 300 << 20  # a spawned crop worker's imports (torch, OpenCV), measured 0.27 GB


def _nbytes(obj) -> int:
    if isinstance(obj, np.ndarray):
        return obj.nbytes
    if isinstance(obj, dict):
        return sum(_nbytes(v) for v in obj.values())
    if isinstance(obj, (list, tuple)):
        return sum(_nbytes(v) for v in obj)
    return sum(_nbytes(v) for v in vars(obj).values()) if hasattr(obj, "__dict__") else 0


def _available_bytes() -> int:
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    return os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")


def cap_loader_workers(asked: int, pairs) -> tuple[int, str | None]:
    """At most one crop worker per core this process may use (more only wait for a core) and as many as
    half the available memory holds, each with its own copy of the pairs: (count, why it was lowered)."""
    if asked <= 0:
        return 0, None
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    each = WORKER_BASE_BYTES + _nbytes(pairs)
    by_memory = int(_available_bytes() // 2 // each)
    n = max(0, min(asked, cores, by_memory))
    if n == asked:
        return n, None
    return n, (f"{asked} asked, {n} used: {cores} core(s), and each worker holds its own copy of the twin pairs "
               f"({each / 2**30:.2f} GB with its imports) in {_available_bytes() / 2**30:.1f} GB of available memory "
               f"(half of it for workers); the weights are the same at any count")


def _mse(out, y, w):
    return ((out - y) ** 2 * (w > 0)).sum() / ((w > 0).sum() * 3).clamp(min=1)


def _loss(net, x, y, w):
    """Mean squared error of the blended output against the twin over the support (the pixels the remover
    may change): what PSNR measures. L1 was tried first and does not train: nearly every support pixel
    already equals its twin, and L1's constant gradient there drowns the few marker pixels."""
    return _mse(x[:, :3] + w * net(x), y, w)


def _psnr(mse: float) -> float:
    return float(10 * np.log10(1.0 / mse)) if mse > 0 else float("inf")


def train_remover(dataset, out: str | Path, steps: int = 3000, batch: int = 16, crop: int = 64,
                  lr: float = 1e-3, seed: int = 0, device: str = "auto", split: str = "train_pbr",
                  variants: tuple[str, ...] = ("marker", "markeraug"), reach: int | None = None,
                  threads: int = 0, progress: bool = True, widths: tuple[int, ...] | None = None,
                  workers: int | None = 0) -> dict:
    """Train and write the model file (atomically); returns the training notes saved in it.
    `dataset`: one render or a list of them (several recipes or room styles teach more than one);
    `threads`: torch intra-op threads on the CPU (0: torch's default, all cores);
    `widths`: the U-Net's four level widths (default DEFAULT_CONFIG's);
    `workers`: processes drawing the crops ahead of the network (0: in this process; None:
    `auto_loader_workers`), equal weights at any count. They are spawned: a script calling this with
    workers needs Python's `if __name__ == "__main__":` guard."""
    datasets = [Path(d) for d in ([dataset] if isinstance(dataset, (str, Path)) else dataset)]
    out = Path(out)
    for d in datasets:
        if not d.is_dir():
            raise DatagenError(f"{d}: dataset folder not found")
    if widths is not None and (len(widths) != 4 or min(widths) < 1):
        raise DatagenError(f"--widths needs four positive widths (the U-Net's levels), got {list(widths)}")
    if steps < 1 or batch < 1 or crop < 16 or crop % 16:
        raise DatagenError(f"--steps and --batch must be >= 1 and --crop a multiple of 16 (>= 16); got steps {steps}, "
                           f"batch {batch}, crop {crop}")
    from ..pose.weights import pick_device
    dev = pick_device(device)  # before anything else: a GPU that is not there is a message, not a traceback
    for d in datasets:
        check_idle(d)  # a render still adding scenes is no training set yet
    if out.is_dir():
        raise DatagenError(f"{out}: is a folder; --out names the model file to write (e.g. remover.pt)")
    for d in datasets:  # the model and its checkpoint beside it would land among the input's images
        if d.resolve() in out.resolve().parents:
            raise DatagenError(f"--out {out}: is inside the input dataset {d}, which is never written; write the "
                               f"model beside it (e.g. --out {d.resolve().parent / 'remover.pt'})")
    if out.exists():
        load_remover(out, "cpu")  # only a remover file is ever replaced (exit 2 names it otherwise)
    cfg = dict(DEFAULT_CONFIG, reach=int(reach) if reach else DEFAULT_CONFIG["reach"],
               widths=[int(w) for w in widths] if widths else DEFAULT_CONFIG["widths"])
    pairs = [p for d in datasets for p in load_pairs(d, split, list(variants), albedo=uses_albedo(cfg))]
    # the markers' size it learns from: inference removes larger ones at the scale of this one
    radii = [r for r in (marker_radius(p.m0) for p in pairs) if r is not None]
    if radii:
        cfg["marker_radius_px"] = round(float(np.median(radii)), 3)
    if threads > 0:
        torch.set_num_threads(threads)
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    net = RemoverNet(tuple(cfg["widths"]), in_ch=CHANNELS[tuple(cfg["inputs"])]).to(dev)
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=lr, total_steps=steps, pct_start=warmup_fraction(steps))
    held = _batch(pairs, cfg, crop, 64, _step_rng(seed, 2**31), augment=False)
    # what makes a checkpoint this run's: a rerun with these settings on these pairs resumes from it
    settings = {"config": cfg, "datasets": [str(d.resolve()) for d in datasets], "pairs": len(pairs), "split": split,
                "variants": list(variants), "steps": steps, "batch": batch, "crop": crop, "lr": lr, "seed": seed}
    ckpt = out.with_name(f".{out.name}.ckpt")
    start, history, run, spent = _resume(ckpt, settings, net, opt, sched, dev)
    from tqdm import tqdm
    workers = (auto_loader_workers(dev, threads) if workers is None else int(workers)) if steps > start else 0
    workers, why = cap_loader_workers(workers, pairs)
    if why:
        log.warning("--workers: %s", why)
    # spawned, not forked: a fork would inherit OpenCV's and OpenMP's thread pools, which hang in a child
    loader = torch.utils.data.DataLoader(
        _Steps(pairs, cfg, crop, batch, seed), batch_size=None, sampler=range(start, steps), num_workers=workers,
        worker_init_fn=_loader_init if workers else None, multiprocessing_context="spawn" if workers else None,
        prefetch_factor=4 if workers else None, pin_memory=dev.type == "cuda")
    t0 = time.perf_counter()
    for step, (x, y, w) in zip(tqdm(range(start, steps), desc="train-remover", disable=not progress, file=sys.stderr,
                                    initial=start, total=steps), loader):
        x, y, w = x.to(dev), y.to(dev), w.to(dev)
        loss = _loss(net, x, y, w)
        if not torch.isfinite(loss):
            raise DatagenError(f"train-remover on {', '.join(map(str, datasets))}: the loss is {float(loss)} at step "
                               f"{step + 1}; no model is written (lower --lr)")
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        run.append(float(loss.detach()))
        if (step + 1) % 50 == 0 or step + 1 == steps:
            history.append(float(np.mean(run)))
            run = []
        if (step + 1) % CHECKPOINT_EVERY == 0 and step + 1 < steps:
            _save_checkpoint(ckpt, settings, step + 1, history, run, spent + time.perf_counter() - t0, net, opt, sched)
    net.eval()
    with torch.no_grad():
        hx, hy, hw = (t.to(dev) for t in held)
        raw_mse = float(_mse(hx[:, 3:6], hy, hw))
        guess_mse = float(_mse(hx[:, 0:3], hy, hw))  # the untrained net's output: the residual's base
        model_mse = float(_loss(net, hx, hy, hw))
    notes = {"dataset": ", ".join(str(d.resolve()) for d in datasets), "split": split, "variants": list(variants), "pairs": len(pairs),
             "resolution": list(pairs[0].marked.shape[1::-1]), "steps": steps, "batch": batch, "crop": crop,
             "lr": lr, "seed": seed, "device": str(dev), "loader_workers": workers, "seconds": round(spent + time.perf_counter() - t0, 1),
             "loss_every_50_steps": history, "check_crops_psnr_raw": _psnr(raw_mse), "check_crops_psnr_model": _psnr(model_mse),
             "check_crops_psnr_guess": _psnr(guess_mse),
             "torch": str(torch.__version__)}
    save_remover(out, net.cpu(), cfg, notes)
    ckpt.unlink(missing_ok=True)
    return notes


def _save_checkpoint(ckpt: Path, settings: dict, step: int, history: list, run: list, seconds: float, net, opt,
                     sched) -> None:
    """Atomic, plain data only (opened weights-only like the model file)."""
    tmp = ckpt.with_name(ckpt.name + ".tmp")
    torch.save({"format": "datagen-remover-checkpoint", "settings": settings, "step": step, "history": history,
                "run": run, "seconds": seconds, "net": net.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict()}, tmp)
    tmp.replace(ckpt)


def _resume(ckpt: Path, settings: dict, net, opt, sched, dev) -> tuple[int, list, list, float]:
    """(first step, loss history, losses since its last entry, seconds spent) from this run's checkpoint;
    (0, [], [], 0) without one. Steps
    draw their crops from (seed, step), so a resumed run trains on the same batches as an unbroken one."""
    if not ckpt.is_file():
        return 0, [], [], 0.0
    fix = f"delete {ckpt} to train from the start"
    try:
        c = torch.load(ckpt, map_location=dev, weights_only=True)
    except Exception as e:  # a weights-only refusal, a truncated file: nothing of it is trusted
        raise DatagenError(f"{ckpt}: unreadable remover checkpoint ({str(e).strip()[:160]}); {fix}") from None
    if not isinstance(c, dict) or c.get("format") != "datagen-remover-checkpoint":
        raise DatagenError(f"{ckpt}: not a remover checkpoint; {fix}")
    from ..pose.weights import non_finite
    found = non_finite({"net": c.get("net"), "opt": c.get("opt")})
    if found:
        raise DatagenError(f"{ckpt}: tensor '{found[0]}' holds {found[1]} NaN or infinite value(s) of {found[2]} (a "
                           f"diverged or damaged training); {fix}")
    if c.get("settings") != settings:
        other = sorted(k for k in settings if (c.get("settings") or {}).get(k) != settings[k])
        raise DatagenError(f"{ckpt}: an unfinished training with other settings ({', '.join(other)}); rerun with "
                           f"those settings to resume it, or {fix}")
    try:
        net.load_state_dict(c["net"])
        opt.load_state_dict(c["opt"])
        sched.load_state_dict(c["sched"])
        c["step"], c["history"], c["run"], c["seconds"]
    except (KeyError, RuntimeError, ValueError, TypeError) as e:
        raise DatagenError(f"{ckpt}: a corrupt remover checkpoint ({str(e).strip()[:160]}); {fix}") from None
    return int(c["step"]), list(c["history"]), list(c["run"]), float(c["seconds"])
