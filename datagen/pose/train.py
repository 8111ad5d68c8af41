"""`datagen train`, for both estimators (their poses: `predict`; devices and weight files: `weights`):
- `gdr` (default): dense model coordinates + visible mask on the zoomed crop, pose by RANSAC-PnP or
  the learned Patch-PnP head (datagen.pose.gdr);
- `regress`: a CNN that regresses the allocentric rotation and scale-invariant translation directly.

Training is seeded and deterministic on the CPU (fixed seeds, deterministic algorithms, no data
loader workers); a checkpoint is written after every epoch and a rerun resumes from it; `--init RUN`
starts from another run's weights (fine-tuning, as the paper did on 200 real images).
`--ema F` writes an exponential moving average of the weights over the last fraction F of the
optimiser steps as model.pt. Off by default: with the cosine schedule annealing to zero, measured
over 3 seeds it neither lowered the spread between seeds nor raised the mean (docs/pose-and-study.md).
Pose loss (the regression net and the gdr Patch-PnP head): a point-matching loss on the allocentric
rotation (mean distance of 256 model points, in diameters, minimised over the object's symmetries:
symmetry-aware) plus L1 on the centre offset and relative depth. gdr adds L1 on the coordinates
(visible pixels, symmetric objects against their closest symmetric target), BCE on the visible mask
and cross-entropy on the 64 surface regions.
"""
from __future__ import annotations

import hashlib
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch import nn

from ..bop.dataset import BopDataset, open_dataset
from ..bop.validate import require_valid
from ..errors import DatagenError
from ..fileio import read_json, write_json_atomic
from ..guard import check_idle, check_out, clean_stale, options_diff, output_lock
from ..ply import read_ply
from .coords import CoordCache, load_models
from .data import ImageCache, load_items, make_sample
from .gdr import LITE0_CROP, GDRNet, gdr_sample
from .geometry import rot6d_to_matrix
from .metrics import model_points, symmetry_rotations
from .augment import DEFAULT_POLICY, LEGACY_POLICY, POLICIES, backgrounds
from .encoder import ENCODERS, weights_path
from .model import PoseNet
from .weights import CHECKPOINT_KEYS, MODEL_KEYS, load_state, load_weights, pick_device, save_torch_atomic

CROP = 64
ESTIMATORS = ("gdr", "regress")
MAX_EPOCHS = 10_000  # the paper trains for hundreds; 10k epochs of even 100 images is days of CPU
MAX_BATCH = 4096  # 64x64 crops: 4096 of them fill a large GPU
DEFAULT_MIN_VISIB = 0.1  # instances less visible than this are not trained on
DEFAULT_EMA = 0.0  # the average's span as a fraction of the run's steps; 0: the last weights (docs/pose-and-study.md: measured)


def dataset_fingerprint(dataset: Path | BopDataset) -> dict:
    """The objects (ids and diameters) a run is tied to; the resolution, where a camera.json says it (a real
    test split may have none: its images carry their own K in scene_camera.json)."""
    ds = open_dataset(dataset)
    info = ds.models_info()
    cam = ds.file("camera.json") if ds.has_file("camera.json") else {}
    objs = {k: round(float(v["diameter"]), 3) for k, v in sorted(info.items(), key=lambda kv: int(kv[0]))}
    return {"objects": objs, "resolution": [cam["width"], cam["height"]] if cam else None,
            "hash": hashlib.sha256(json.dumps(objs, sort_keys=True).encode()).hexdigest()[:12]}


class ObjectTables:
    """Per-object constants on the device: model points (in diameters) and symmetry rotations."""

    def __init__(self, dataset: Path | BopDataset, obj_ids: list[int], device, n_points: int = 256):
        ds = open_dataset(dataset)
        dataset = ds.root
        info = {int(k): v for k, v in ds.models_info().items()}
        self.obj_ids = obj_ids
        self.index = {o: i for i, o in enumerate(obj_ids)}
        self.diameter = {o: float(info[o]["diameter"]) for o in obj_ids}
        pts = [model_points(read_ply(dataset / "models" / f"obj_{o:06d}.ply").trimesh(), n_points, seed=o)
               / self.diameter[o] for o in obj_ids]
        self.points = torch.tensor(np.stack(pts), dtype=torch.float32, device=device)  # (O, N, 3)
        syms = [symmetry_rotations(info[o]) for o in obj_ids]
        m = max(len(s) for s in syms)
        padded = [np.concatenate([s, np.repeat(s[:1], m - len(s), 0)]) for s in syms]  # repeat identity
        self.syms = torch.tensor(np.stack(padded), dtype=torch.float32, device=device)  # (O, S, 3, 3)


def pose_loss(pred: torch.Tensor, target: torch.Tensor, oi: torch.Tensor, tables: ObjectTables) -> torch.Tensor:
    Rp = rot6d_to_matrix(pred[:, :6])
    Rg = rot6d_to_matrix(target[:, :6])
    P = tables.points[oi]                                  # (B, N, 3)
    S = tables.syms[oi]                                    # (B, S, 3, 3)
    pp = P @ Rp.transpose(1, 2)                            # (B, N, 3)
    pg = torch.einsum("bnk,bsjk,bij->bsni", P, S, Rg)      # GT points under each symmetry
    lr = (pp[:, None] - pg).norm(dim=-1).mean(-1).min(dim=1).values
    lt = (pred[:, 6:8] - target[:, 6:8]).abs().sum(-1) + (pred[:, 8] - target[:, 8]).abs()
    return (lr + lt).mean()


def ema_decay(fraction: float, steps: int) -> float:
    """The per-step decay whose average spans `fraction` of `steps` optimiser steps (1 / (1 - decay)
    steps); 0 (no averaging: the last weights) when that span is under two steps."""
    span = fraction * steps
    return 1.0 - 1.0 / span if span >= 2 else 0.0


class WeightAverage:
    """An exponential moving average of a network's weights and batch-norm statistics. The first
    updates are a plain running mean (decay n / (n + 1) until that passes `decay`), so the average
    carries no weight of the random initialisation whatever the run's length."""

    def __init__(self, model: nn.Module, decay: float):
        from torch.optim.swa_utils import AveragedModel

        def avg(mine: list, theirs: list, n: torch.Tensor) -> None:  # one call per dtype group
            if not mine[0].is_floating_point():  # num_batches_tracked: the model's own count
                torch._foreach_copy_(mine, theirs)
                return
            d = min(decay, float(n) / (float(n) + 1.0))
            torch._foreach_lerp_(mine, theirs, 1.0 - d)

        self.avg = AveragedModel(model, multi_avg_fn=avg, use_buffers=True)

    def update(self, model: nn.Module) -> None:
        self.avg.update_parameters(model)

    def weights(self) -> dict:
        return self.avg.module.state_dict()


def train(dataset: str | Path, run: str | Path, epochs: int = 30, seed: int = 0, device: str = "auto",
          batch: int = 32, lr: float = 1e-3, init: str | Path | None = None, progress: bool = True,
          split: str = "train_pbr", estimator: str = "gdr", coords_cache: str | Path | None = None,
          ema: float = DEFAULT_EMA, encoder: str = "scratch", augment: str | None = None,
          min_visib: float = DEFAULT_MIN_VISIB) -> dict:
    """Train (or resume, or find finished) a run. A run folder holding a run or checkpoint made with other
    settings or from a dataset that changed since is never overwritten: the command stops and says so.
    `coords_cache`: where gdr's ray-cast coordinate targets are kept (default RUN/coords); variants that
    share labels can share one folder. `augment`: the appearance policy (datagen.pose.augment; default
    DEFAULT_POLICY for gdr, basic for regress); `min_visib`: instances less visible than this fraction are not trained on."""
    dataset = Path(dataset)
    if not (dataset / "models" / "models_info.json").is_file():
        raise DatagenError(f"{dataset}: models/models_info.json not found; not a BOP dataset root (the estimator "
                           f"needs the models)")
    if estimator not in ESTIMATORS:
        raise DatagenError(f"--estimator must be one of {', '.join(ESTIMATORS)}, got '{estimator}'")
    if encoder not in ENCODERS:
        raise DatagenError(f"--encoder must be one of {', '.join(ENCODERS)}, got '{encoder}'")
    if encoder != "scratch" and estimator != "gdr":
        raise DatagenError(f"--encoder {encoder} is the gdr estimator's; the regress network has its own (use "
                           f"--estimator gdr, or --encoder scratch)")
    if augment is None:
        augment = DEFAULT_POLICY if estimator == "gdr" else LEGACY_POLICY
    if augment not in POLICIES:
        raise DatagenError(f"--augment must be one of {', '.join(POLICIES)}, got '{augment}'")
    if not (np.isfinite(min_visib) and 0 <= min_visib <= 1):
        raise DatagenError(f"--min-visib must be in 0..1 (a visible fraction, e.g. 0.3), got {min_visib}")
    if augment == "sim2real" and estimator != "gdr":
        raise DatagenError("--augment sim2real is the gdr estimator's (its backgrounds need the silhouettes gdr "
                           "casts); use --estimator gdr, or --augment basic")
    if augment == "sim2real":
        backgrounds()  # the environment maps are there: refused before anything is written
    if encoder != "scratch":
        weights_path()  # the pretrained weights are installed: refused before anything is written
    if not (1 <= epochs <= MAX_EPOCHS and 2 <= batch <= MAX_BATCH and np.isfinite(lr) and lr > 0):
        # batch 1 would skip every step (batch norm needs two crops) and write an untrained model
        raise DatagenError(f"--epochs must be in 1..{MAX_EPOCHS}, --batch in 2..{MAX_BATCH} and --lr > 0 "
                           f"(got {epochs}, {batch}, {lr})")
    if not (np.isfinite(ema) and 0 <= ema <= 1):
        raise DatagenError(f"--ema must be in 0..1 (the fraction of the run's steps the weight average spans; 0: "
                           f"the last weights), got {ema}")
    pick_device(device)  # a GPU that is not there is refused before anything is written
    check_idle(dataset)  # a render still adding scenes is no training set yet
    run = check_out(run, "--out", inputs=(dataset,))
    if coords_cache is not None:
        coords_cache = check_out(coords_cache, "--coords-cache", inputs=(dataset,))
    with output_lock(run):
        return _train_locked(dataset, run, epochs, seed, device, batch, lr, init, progress, split,
                             (estimator, encoder, augment, float(min_visib)),
                             Path(coords_cache) if coords_cache else run / "coords", float(ema))


def _train_locked(dataset, run, epochs, seed, device, batch, lr, init, progress, split, estimator, coords_dir,
                  ema) -> dict:
    estimator, encoder, policy, min_visib = estimator
    ds = open_dataset(dataset)  # one handle: validation's reads serve the fingerprint and the crops
    fp = dataset_fingerprint(ds)
    cfg = {"dataset": str(dataset.resolve()), "split": split, "epochs": epochs, "seed": seed, "batch": batch, "lr": lr,
           "crop": LITE0_CROP if encoder == "lite0" else CROP, "fingerprint": fp, "init": str(init) if init else None,
           "data": ds.fingerprint(dataset / split, dataset / "models")}
    if estimator != "regress":  # runs made before gdr existed have no such key and stay valid
        cfg["estimator"] = estimator
    if encoder != "scratch":  # likewise runs made before the pretrained encoder
        cfg["encoder"] = encoder
    if ema > 0:  # likewise runs made before the weight average (they are ema 0)
        cfg["ema"] = ema
    if policy != LEGACY_POLICY:  # likewise runs made before the augmentation policies
        cfg["augment"] = policy
    if min_visib != DEFAULT_MIN_VISIB:
        cfg["min_visib"] = min_visib
    done = run / "run.json"
    ckpt = run / "checkpoint.pt"
    if done.is_file():
        rec = read_json(done)
        old = rec.get("config") or {}
        if {k: v for k, v in old.items() if k != "obj_ids"} == cfg and (run / "model.pt").is_file():
            return rec
        raise DatagenError(f"{run}: holds a run trained otherwise ({_why(old, cfg)}); it is never overwritten: "
                           f"choose a new --out, or delete {run} to retrain")
    require_valid(dataset, [split], why="; training reads it", dataset=ds)
    items = load_items(ds, split, min_visib=min_visib)
    obj_ids = sorted({it.obj_id for it in items})
    cfg["obj_ids"] = obj_ids
    dev = pick_device(device)
    clean_stale(run, (".*.tmp", "*.pt.tmp"))  # a killed run's half-written model or checkpoint (old or new name)
    c = None
    ckpt_fix = f"delete it to train {run} from the start, or choose a new --out"
    if ckpt.is_file():
        c = load_weights(ckpt, dev, CHECKPOINT_KEYS, ckpt_fix)
        if c.get("config") != cfg:
            raise DatagenError(f"{ckpt}: an unfinished run with other settings ({_why(c.get('config') or {}, cfg)}); "
                               f"it is never overwritten: rerun with its settings to resume, choose a new --out, "
                               f"or delete {run}")
    state = None
    init_fix = "pass --init a finished `datagen train` run folder"
    if init:  # checked before anything (the coordinate cache) is written
        src = Path(init) / "model.pt"
        if not src.is_file():
            raise DatagenError(f"{src}: no trained model to start from (--init)")
        state = load_weights(src, dev, MODEL_KEYS, init_fix)
        if state.get("obj_ids") != obj_ids:
            raise DatagenError(f"{src}: trained for objects {state.get('obj_ids')}, this dataset has {obj_ids}")
        if (state.get("config") or {}).get("estimator", "regress") != estimator:
            raise DatagenError(f"{src}: a '{(state.get('config') or {}).get('estimator', 'regress')}' model; --init "
                               f"needs a run of the same --estimator ({estimator})")
        if (state.get("config") or {}).get("encoder", "scratch") != encoder:
            raise DatagenError(f"{src}: a model with the '{(state.get('config') or {}).get('encoder', 'scratch')}' "
                               f"encoder; --init needs a run of the same --encoder ({encoder})")
    torch.manual_seed(seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    tables = ObjectTables(ds, obj_ids, dev)
    gdr = estimator == "gdr"
    if gdr:
        models = load_models(ds, obj_ids)
        coords = CoordCache(models, coords_dir)
        model = GDRNet(len(obj_ids), encoder=encoder, pretrained=state is None and c is None).to(dev)
    else:
        model = PoseNet(len(obj_ids)).to(dev)
    if state is not None:
        load_state(model, state, Path(init) / "model.pt", init_fix)
    opt = torch.optim.AdamW(model.parameters(), lr=lr, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(1, epochs))
    starts = _batch_starts(len(items), batch)
    average = WeightAverage(model, ema_decay(ema, epochs * len(starts))) if ema > 0 else None
    start, history = 0, []
    if c is not None:
        start, history = _resume(c, ckpt, ckpt_fix, model, opt, sched, epochs, average)
    # training time over every run that resumed this one (a killed run leaves its epochs' time here)
    before = float(c.get("seconds", 0.0)) if c is not None and isinstance(c.get("seconds"), (int, float)) else 0.0
    cache = ImageCache()
    from tqdm import tqdm
    t0 = time.perf_counter()
    for epoch in range(start, epochs):
        model.train()
        rng = np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(epoch,)))
        order = rng.permutation(len(items))
        losses = []
        bar = tqdm(starts, desc=f"epoch {epoch + 1}/{epochs}", disable=not progress, file=sys.stderr, leave=False)
        for b0 in bar:
            idx = order[b0:b0 + batch]
            o = torch.tensor([tables.index[items[i].obj_id] for i in idx], device=dev)
            if gdr:
                xs, tgs = [], []
                for i in idx:
                    it = items[i]
                    x, tg, *_ = gdr_sample(it, cache, coords, models[it.obj_id], tables.diameter[it.obj_id], rng,
                                           crop=model.crop, policy=policy)
                    xs.append(x)
                    tgs.append(tg)
                x = torch.from_numpy(np.stack(xs)).to(dev)
                tg = [torch.from_numpy(np.stack([t[k] for t in tgs])).to(dev) for k in range(4)]
                loss = gdr_loss(model(x, o), tg, o, tables)
            else:
                xs, ys = [], []
                for i in idx:
                    it = items[i]
                    x, y, _, _ = make_sample(it, cache, CROP, tables.diameter[it.obj_id], rng)
                    xs.append(x)
                    ys.append(y)
                x = torch.from_numpy(np.stack(xs)).to(dev)
                y = torch.from_numpy(np.stack(ys)).to(dev)
                loss = pose_loss(model(x, o), y, o, tables)
            if not torch.isfinite(loss):
                raise DatagenError(f"training {dataset}: the loss is {float(loss.detach())} at epoch {epoch + 1}, batch "
                                   f"{b0 // batch + 1}; no model is written (check the labels with `datagen "
                                   f"validate {dataset}`, or lower --lr)")
            opt.zero_grad()
            loss.backward()
            opt.step()
            if average is not None:
                average.update(model)
            losses.append(float(loss.detach()))
            bar.set_postfix(loss=f"{np.mean(losses):.4f}")
        sched.step()
        history.append(float(np.mean(losses)) if losses else float("nan"))
        save_torch_atomic({"model": model.state_dict(), "opt": opt.state_dict(), "sched": sched.state_dict(),
                           "epoch": epoch + 1, "history": history, "config": cfg,
                           "torch_rng": torch.get_rng_state(), "seconds": before + time.perf_counter() - t0}
                          | ({"ema": average.avg.state_dict()} if average is not None else {}), ckpt)
    final = average.weights() if average is not None else model.state_dict()
    save_torch_atomic({"model": final, "obj_ids": obj_ids, "config": cfg}, run / "model.pt")
    rec = {"config": cfg, "loss_history": history, "instances": len(items),
           "seconds": round(before + time.perf_counter() - t0, 2), "device": str(dev)}
    write_json_atomic(done, rec)
    return rec


def _batch_starts(n: int, batch: int) -> list[int]:
    """Where each batch an epoch trains starts: a last batch of one crop is left out (batch norm needs
    two; the shuffle brings it back next epoch) unless it is the whole training set."""
    starts = list(range(0, n, batch))
    if len(starts) > 1 and n - starts[-1] < 2:
        starts.pop()
    return starts


def _resume(c: dict, ckpt: Path, fix: str, model, opt, sched, epochs: int, average=None) -> tuple[int, list]:
    """Network, optimiser, schedule and RNG from a checkpoint whose every part is checked first."""
    start, history = c["epoch"], c["history"]
    if not (0 <= start <= epochs and len(history) == start
            and all(isinstance(x, float) for x in history)):
        raise DatagenError(f"{ckpt}: epoch {start} with {len(history)} losses does not fit a run of {epochs} "
                           f"epochs; {fix}")
    load_state(model, c, ckpt, fix)
    try:
        opt.load_state_dict(c["opt"])
        sched.load_state_dict(c["sched"])
        torch.set_rng_state(c["torch_rng"])
        if average is not None:
            if not isinstance(c.get("ema"), dict):
                raise KeyError("no weight average ('ema')")
            average.avg.load_state_dict(c["ema"])
    except (ValueError, KeyError, RuntimeError, TypeError, IndexError) as e:
        raise DatagenError(f"{ckpt}: optimiser, schedule or random state of another run ({str(e)[:120]}); "
                           f"{fix}") from None
    return start, list(history)


def gdr_loss(pred, target, oi, tables) -> torch.Tensor:
    """L1 on the coordinates of visible pixels + BCE on the visible mask + cross-entropy on the surface
    regions of visible pixels + the Patch-PnP head's pose loss."""
    p_xyz, p_logit, p_region, p_pose = pred
    xyz, vis, pose, region = target
    w = vis[:, None]
    l_xyz = ((p_xyz - xyz).abs() * w).sum((1, 2, 3)) / (3 * w.sum((1, 2, 3)).clamp(min=1.0))
    l_mask = nn.functional.binary_cross_entropy_with_logits(p_logit, vis, reduction="none").mean((1, 2))
    l_region = nn.functional.cross_entropy(p_region, region, ignore_index=-1) if (region >= 0).any() else 0.0
    return (l_xyz + l_mask).mean() + l_region + pose_loss(p_pose, pose, oi, tables)


def _why(old: dict, new: dict) -> str:
    """What differs between two run configs (obj_ids follow from the data; `data` is a fingerprint)."""
    strip = ("obj_ids", "data")
    parts = [options_diff({k: v for k, v in old.items() if k not in strip},
                          {k: v for k, v in new.items() if k not in strip})]
    parts = [p for p in parts if p != "none"]
    if old.get("data") != new.get("data"):
        parts.append("the dataset's files changed since")
    if "augment" not in old and new.get("augment") and old.get("estimator") == "gdr":
        parts.append("a run made without the key trained with --augment basic: pass it to go on with this run")
    return "; ".join(parts) or "unknown settings"


