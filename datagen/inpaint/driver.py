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
from pathlib import Path

from ..bop.reader import find_image, list_scenes
from ..errors import DatagenError
from ..fileio import image_size, read_image, read_json, write_image_atomic, write_json_atomic
from ..mask_stage import image_folder, load_masks_record
from .backends import get_backend
from .passes import MODES, run_passes

# Chosen by the fidelity report on the default dataset (README, "Marker removal"): FSR continues
# texture and beats the diffusion backends; the feathered second pass beats the paper's second pass.
DEFAULT_BACKEND = "fsr"
DEFAULT_MODE = "feather"


def mask_pair(record: dict) -> tuple[str, str]:
    """The folders of the two dilated masks (the two smallest non-zero dilations recorded)."""
    d = [n for n in record["dilations"] if n > 0]
    if len(d) < 2:
        raise DatagenError(f"masks.json: {record['split']}/{record['variant']} has dilations {record['dilations']}; "
                           f"two-pass inpainting needs two (e.g. --dilations 4,8)")
    return f"mask_{record['variant']}_d{d[0]}", f"mask_{record['variant']}_d{d[1]}"


def plan_inpaint(dataset: Path, split: str, variant: str):
    rec = load_masks_record(dataset, split, variant)
    f4, f8 = mask_pair(rec)
    jobs = []
    for sd in list_scenes(Path(dataset) / split):
        ids = sorted(int(k) for k in read_json(sd / "scene_gt.json"))
        for im in ids:
            img = find_image(sd, image_folder(sd, variant), im)
            if img is None:
                raise DatagenError(f"{sd / image_folder(sd, variant)}: image {im:06d} missing")
            m4, m8 = sd / f4 / f"{im:06d}.png", sd / f8 / f"{im:06d}.png"
            for m in (m4, m8):
                if not m.is_file():
                    raise DatagenError(f"{m}: mask missing; re-run `datagen masks`")
            jobs.append((sd, im, img, m4, m8))
    return rec, jobs


def inpaint_dataset(dataset: str | Path, split: str = "train_pbr", variant: str = "marker",
                    backend: str = DEFAULT_BACKEND, name: str = "rgb_inpaint", mode: str = DEFAULT_MODE,
                    lama_weights: str | None = None, device: str = "auto", progress: bool = True) -> dict:
    dataset = Path(dataset)
    if mode not in MODES:
        raise DatagenError(f"--mode must be one of {list(MODES)}, got '{mode}'")
    if not name or "/" in name or name.startswith(("rgb_marker", "depth", "mask")) or name == "rgb":
        raise DatagenError(f"--name '{name}' would overwrite an input folder; choose a new one (e.g. rgb_inpaint)")
    fn = get_backend(backend, lama_weights=lama_weights, device=device)
    rec, jobs = plan_inpaint(dataset, split, variant)
    # sizes checked before any output exists
    for sd, im, img_p, m4_p, m8_p in jobs:
        w, h = image_size(img_p)
        for m_p in (m4_p, m8_p):
            mw, mh = image_size(m_p)
            if (mw, mh) != (w, h):
                raise DatagenError(f"{m_p}: mask is {mw}x{mh} but {img_p} is {w}x{h}")
    from tqdm import tqdm
    t0 = time.perf_counter()
    by_scene: dict[Path, list] = {}
    for j in jobs:
        by_scene.setdefault(j[0], []).append(j)
    for sd, sj in tqdm(by_scene.items(), desc=f"inpaint {backend}", unit="scene", disable=not progress,
                       file=sys.stderr):
        tmp = sd / f".{name}.tmp_{os.getpid()}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir()
        try:
            for _, im, img_p, m4_p, m8_p in sj:
                img = read_image(img_p)
                m4 = read_image(m4_p, unchanged=True) > 0
                m8 = read_image(m8_p, unchanged=True) > 0
                _, out = run_passes(img, m4, m8, fn, mode)
                write_image_atomic(tmp / f"{im:06d}{img_p.suffix}", out)
            shutil.rmtree(sd / name, ignore_errors=True)
            os.rename(tmp, sd / name)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
    seconds = time.perf_counter() - t0
    record = {"name": name, "split": split, "variant": variant, "backend": backend, "mode": mode,
              "masks": list(mask_pair(rec)), "dilations": rec["dilations"], "element": rec["element"],
              "images": len(jobs), "seconds": round(seconds, 3),
              "lama_weights": str(lama_weights) if backend == "lama" else None}
    path = dataset / "inpaint.json"
    existing = read_json(path) if path.is_file() else {}
    existing[f"{split}/{name}"] = record
    write_json_atomic(path, existing)
    return record
