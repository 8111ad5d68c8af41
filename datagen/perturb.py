"""Gaussian label noise: pose labels perturbed, images shared, inputs never touched.

Noise models (sigma_R in degrees, sigma_t in mm):
- `axis` (default): R' = R exp([w]x), w ~ N(0, sigma_R^2 I) in the object frame; t' = t + N(0,
  sigma_t^2 I) in the camera frame. The rotation error angle |w| is Maxwell distributed with mean
  2 sigma_R sqrt(2/pi).
- `euler`: R' = R Rxyz(a, b, c) with a, b, c ~ N(0, sigma_R) (as in the paper's scripts); same t.
- `annotation`: fitted to the paper's Table 1: t + N(0.1, 2.2^2) per camera axis (the paper's
  dt ~ N(0.1, 2.2), read as per-axis mean and standard deviation), and the `axis` rotation with
  sigma_R = 1.5 deg, whose mean error angle 2.4 deg matches the table's histogram mean (76 of 112
  under 2 deg, 10 above 6 deg); the paper could not fit the rotation, so this is our assumption.

Masks and scene_gt_info.json are kept as they are: they come from the images, as in the paper's
study, where only the labels were wrong. scene_gt_noise.json records the noise of every instance.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .bop.dataset import BopDataset, open_dataset
from .bop.reader import label_pose
from .bop.validate import require_valid
from .errors import DatagenError
from .fileio import read_json, write_json_atomic
from .guard import check_out, clean_stale, fingerprint, options_diff, output_lock, write_content_record
from .links import disk_usage, link_or_copy, link_tree

MODELS = ("axis", "euler", "annotation")
PAPER_GRID = {"sigma_r": (0.0, 2.5, 5.0), "sigma_t": (0.0, 2.0, 4.0, 8.0)}
LABEL_FILES = {"scene_gt.json"}


def sample_noise(rng: np.random.Generator, n: int, sigma_r: float, sigma_t: float, model: str = "axis"):
    """(R_noise (n,3,3), dt (n,3) mm, rotvec_deg (n,3)) for n instances."""
    if model == "annotation":
        sigma_r, t_mean, t_std = 1.5, 0.1, 2.2
    else:
        t_mean, t_std = 0.0, sigma_t
    if model in ("axis", "annotation"):
        w = rng.normal(0.0, np.radians(sigma_r), (n, 3)) if sigma_r > 0 else np.zeros((n, 3))
        R = Rotation.from_rotvec(w).as_matrix()
        rv = np.degrees(w)
    elif model == "euler":
        e = rng.normal(0.0, sigma_r, (n, 3)) if sigma_r > 0 else np.zeros((n, 3))
        rot = Rotation.from_euler("xyz", e, degrees=True)
        R, rv = rot.as_matrix(), np.degrees(rot.as_rotvec())
    else:
        raise DatagenError(f"unknown noise model '{model}'; choose from {list(MODELS)}")
    dt = t_mean + (rng.normal(0.0, t_std, (n, 3)) if t_std > 0 else np.zeros((n, 3)))
    if sigma_r == 0:
        R = np.broadcast_to(np.eye(3), (n, 3, 3)).copy()
    return R, dt, rv


def noise_name(sigma_r: float, sigma_t: float) -> str:
    """Folder/dataset name without '_' or '-' (the BOP toolkit splits result names on them)."""
    def f(x):
        return f"{x:g}"
    return f"noiseR{f(sigma_r)}t{f(sigma_t)}"


def perturb_dataset(dataset: str | Path, out: str | Path, sigma_r: float, sigma_t: float, seed: int = 0,
                    model: str = "axis", split: str = "train_pbr") -> dict:
    """One noisy copy of a dataset. An existing OUT is reused only when made with the same options from
    unchanged inputs; otherwise the command stops and says how to rebuild it."""
    ds = open_dataset(dataset)
    job = _plan(ds, out, sigma_r, sigma_t, seed, model, split)
    if job["done"] is None:
        require_valid(dataset, why="; perturb copies it", dataset=ds)
    return _run(job)


def _plan(ds: BopDataset, out, sigma_r: float, sigma_t: float, seed: int, model: str, split: str,
          inputs: str | None = None) -> dict:
    """Everything one perturbation will do, checked before anything is written: arguments, the output
    folder (new, or this perturbation done before), and every noisy label (a valid pose). `ds`: the source's
    handle (its scenes and labels read once for every point of a grid); `inputs`: its fingerprint, if taken."""
    dataset = ds.root
    if not (np.isfinite(sigma_r) and np.isfinite(sigma_t)) or sigma_r < 0 or sigma_t < 0:
        raise DatagenError(f"--sigma-r and --sigma-t must be finite and >= 0 (got {sigma_r}, {sigma_t})")
    if model not in MODELS:
        raise DatagenError(f"unknown noise model '{model}'; choose from {list(MODELS)}")
    out = check_out(out, "--out", inputs=(dataset,))
    if not (dataset / "camera.json").is_file():
        raise DatagenError(f"{dataset}: camera.json not found; not a BOP dataset root")
    options = {"source": str(dataset.resolve()), "split": split, "model": model, "sigma_r_deg": sigma_r,
               "sigma_t_mm": sigma_t, "seed": seed}
    job = {"handle": ds, "out": out, "options": options,
           "inputs": inputs if inputs is not None else fingerprint(dataset), "scenes": ds.scenes(split)}
    job["done"] = _existing(job)
    return job


def _existing(job: dict) -> dict | None:
    """The record of this perturbation when OUT already holds it; None when OUT is new; else refused."""
    out, options = job["out"], job["options"]
    if not out.exists():
        return None
    rec = read_json(out / "perturb.json") if (out / "perturb.json").is_file() else None
    if rec is not None and rec.get("options") == options and rec.get("inputs") == job["inputs"]:
        return rec  # complete: resumable no-op
    why = ("it holds no finished perturbation" if rec is None else
           f"it was made with other options ({options_diff(rec.get('options') or {}, options)})"
           if rec.get("options") != options else f"its source {job['handle'].root} changed since")
    raise DatagenError(f"{out}: exists, but {why}; delete it to rebuild, or choose another --out")


def _run(job: dict) -> dict:
    out = job["out"]
    lock = out.parent / f".{out.name}.lock"
    with output_lock(out.parent, lock_file=lock):
        done = _existing(job)  # again, under the lock
        if done is not None:
            return done
        labels = _noisy_labels(job["handle"], job["scenes"], job["options"])
        clean_stale(out.parent, (f".{out.name}.tmp_*",), lock_file=lock)
        return _perturb_into(job["handle"].root, out, labels, job["options"], job["inputs"])


def _noisy_labels(ds: BopDataset, scenes: list[Path], options: dict) -> dict:
    """Per scene, the noisy scene_gt and its noise record, made in memory and checked as `datagen validate`
    checks poses, so a perturbation that would write an invalid label is refused before it writes."""
    from .bop.validate import pose_problems
    model, sigma_r, sigma_t, seed = (options[k] for k in ("model", "sigma_r_deg", "sigma_t_mm", "seed"))
    info = ds.models_info() if ds.has_file("models/models_info.json") else {}
    out = {}
    for sd in scenes:
        gt = ds.gt(sd)
        before = ds.noise(sd)  # a perturbed input
        rng = np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(int(sd.name),)))
        keys = sorted(gt, key=int)
        n = sum(len(gt[k]) for k in keys)
        Rn, dt, rv = sample_noise(rng, n, sigma_r, sigma_t, model)
        new_gt, noise, i = {}, {}, 0
        for k in keys:
            new_gt[k], noise[k] = [], []
            for g, inst in enumerate(gt[k]):
                R, t = label_pose(inst, f"{sd / 'scene_gt.json'}: image {k} instance {g}")
                R2 = R @ Rn[i] if sigma_r > 0 or model == "annotation" else R
                t2 = t + dt[i] if sigma_t > 0 or model == "annotation" else t
                diam = float((info.get(str(inst["obj_id"])) or {}).get("diameter", 100.0))
                for msg in pose_problems(R2, t2, diam):
                    raise DatagenError(f"--sigma-r {sigma_r:g} --sigma-t {sigma_t:g}: the noisy label of "
                                       f"{sd / 'scene_gt.json'} image {k} instance {g} would be invalid ({msg}); "
                                       f"choose smaller sigmas")
                new_gt[k].append({**inst, "cam_R_m2c": R2.ravel().tolist(), "cam_t_m2c": t2.tolist()})
                rec = {"rotvec_deg": rv[i].tolist(), "angle_deg": float(np.linalg.norm(rv[i])), "dt_mm": dt[i].tolist()}
                if before is not None:  # the offset from the labels the depth images show, for validate
                    prev = before[k][g]
                    rec["dt_from_source_mm"] = (np.array(prev.get("dt_from_source_mm", prev["dt_mm"])) + dt[i]).tolist()
                noise[k].append(rec)
                i += 1
        out[sd] = (new_gt, noise)
    return out


def _perturb_into(dataset: Path, out: Path, labels: dict, options: dict, inputs: str) -> dict:
    from .bop.validate import NOISE_FILE
    split, model, sigma_r, sigma_t, seed = (options[k] for k in ("split", "model", "sigma_r_deg", "sigma_t_mm",
                                                                 "seed"))
    tmp = out.with_name(f".{out.name}.tmp_{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        for p in sorted(dataset.iterdir()):
            if p.name.startswith("."):  # records and locks describe the source, not the copy
                continue
            if p.is_file() and p.suffix in (".json", ".yaml"):
                link_or_copy(p, tmp / p.name)
            elif p.is_dir() and p.name != split and not p.name.startswith("."):
                link_tree(p, tmp / p.name)  # models/, test splits: unchanged
        angles, dts = [], []
        for sd, (new_gt, noise) in labels.items():
            dst = tmp / split / sd.name
            for p in sorted(sd.iterdir()):
                if p.name.startswith("."):
                    continue
                if p.is_dir():
                    link_tree(p, dst / p.name)
                elif p.name not in LABEL_FILES and p.name != NOISE_FILE:
                    link_or_copy(p, dst / p.name)
            write_json_atomic(dst / "scene_gt.json", new_gt)
            write_json_atomic(dst / NOISE_FILE, noise)
            for k in sorted(noise, key=int):
                angles += [e["angle_deg"] for e in noise[k]]
                dts += [e["dt_mm"] for e in noise[k]]
        dts = np.array(dts, float).reshape(-1, 3)
        record = {"source": str(dataset), "split": split, "model": model, "sigma_r_deg": sigma_r,
                  "sigma_t_mm": sigma_t, "seed": seed, "instances": len(angles),
                  "measured": {"mean_angle_deg": float(np.mean(angles)) if angles else 0.0,
                               "dt_std_mm": dts.std(0).tolist() if len(dts) else [0, 0, 0]},
                  "masks": "kept (image-derived)", "gt_info": "kept (image-derived)",
                  "options": options, "inputs": inputs}
        write_json_atomic(tmp / "perturb.json", record)
        write_content_record(tmp, "perturb")
        os.rename(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    record["disk"] = disk_usage(out, besides=dataset)
    return record


def perturb_grid(dataset, out, sigmas_r, sigmas_t, seed=0, model="axis", split="train_pbr",
                 points: list[tuple[float, float]] | None = None) -> list[dict]:
    """Every (sigma_R, sigma_t) of the grid, or only `points` of it (a thinned grid). Every point is
    checked before the first is written, so a refused grid writes nothing."""
    dataset = Path(dataset)
    out = check_out(out, "--out", inputs=(dataset,))
    if any(s < 0 for s in list(sigmas_r) + list(sigmas_t)):
        raise DatagenError(f"sigmas must be >= 0 (got sigma_R {list(sigmas_r)}, sigma_t {list(sigmas_t)})")
    points = points if points is not None else [(r, t) for r in sigmas_r for t in sigmas_t]
    ds = open_dataset(dataset)  # one handle and one fingerprint for every point of the grid
    inputs = fingerprint(dataset)
    jobs = [_plan(ds, out / noise_name(r, t), r, t, seed, model, split, inputs) for r, t in points]
    if any(j["done"] is None for j in jobs):
        require_valid(dataset, why="; perturb copies it", dataset=ds)
        for j in jobs:  # every noisy label checked before anything is written
            if j["done"] is None:
                _noisy_labels(ds, j["scenes"], j["options"])
    return [_run(j) for j in jobs]
