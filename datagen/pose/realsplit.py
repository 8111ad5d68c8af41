"""`datagen real-split`: a real BOP split cut into a part to fine-tune on and a part to score on (the paper
fine-tuned on 200 real images), as one BOP dataset any trainer reads.

Real test splits ship RGB and poses, often no depth and no masks. The parts are whole blocks of consecutive
frames taken in turn (tune, eval, tune, ...), with `gap` frames left out at every change, so no eval frame
is a neighbour of a training one (neighbouring frames of a sequence are nearly the same image). Each part
gets `mask/` and `mask_visib/` ray-cast from the annotated objects (the nearest annotated surface wins:
datagen.pose.stages.image_masks), its images linked, never copied, and scene_gt_info.json made from those
masks (boxes, pixel counts and visible fractions agree with them, as every BOP reader expects).
Train on `tune` with `datagen train OUT --split tune [--init RUN]`, score on `eval` with
`datagen real-test --real OUT:eval`.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from ..bop.dataset import open_dataset
from ..bop.reader import camera_K, find_image, label_pose
from ..bop.writer import targets_file
from ..errors import DatagenError
from ..fileio import write_json_atomic
from ..labels import amodal_canvas, gt_info
from ..raycast import cast_object
from ..guard import check_out, clean_stale, fingerprint, output_lock, read_record, record_path, replace_dir
from .coords import CoordCache, load_models
from .data import box_of
from .realtest import _obj_id, parse_spec
from .stages import full_image, image_masks

PARTS = ("tune", "eval")
VERSION = 1


def assign_frames(ims: list[int], block: int, gap: int) -> dict[int, str]:
    """{im_id: part} for one scene's frames in sequence order: blocks of `block` frames alternate between
    tune and eval, and the first `gap` frames of every block after the first are left out."""
    if block < 1 or gap < 0 or gap >= block:
        raise DatagenError(f"--block must be >= 1 and --gap in 0..block-1 (got block {block}, gap {gap})")
    got = {}
    for pos, im in enumerate(sorted(ims)):
        b, off = divmod(pos, block)
        if b > 0 and off < gap:
            continue
        got[im] = PARTS[b % 2]
    return got


def real_split(real: str, out: str | Path, block: int = 10, gap: int = 2) -> dict:
    """Write OUT (models/, camera.json, tune/ and eval/ with masks); returns {part: {images, instances}}. A rerun
    with the same inputs and settings leaves OUT as it is; other ones rebuild it (only an OUT this command
    wrote is replaced)."""
    root, split = parse_spec(real, "--real")
    out = check_out(out, "--out", inputs=(root,))
    inputs = {"real": str(root.resolve()), "split": split, "block": block, "gap": gap, "version": VERSION,
              "files": fingerprint(root / split, root / "models")}
    lock = out.parent / f".{out.name}.lock"  # beside OUT: a rebuild replaces OUT whole
    with output_lock(out.parent, lock_file=lock):
        rec = read_record(out)
        if rec and rec.get("inputs") == inputs and all((out / p).is_dir() for p in PARTS):
            return rec["summary"]
        if out.is_dir() and any(out.iterdir()) and not (rec and rec.get("stage") == "real-split"):
            raise DatagenError(f"--out {out}: holds files `datagen real-split` did not write; choose a new or empty "
                               f"folder")
        clean_stale(out.parent, (f".{out.name}.tmp_*", f".{out.name}.old_*"), lock_file=lock)  # a killed run's
        return _build(root, split, out, block, gap, inputs)


def _build(root: Path, split: str, out: Path, block: int, gap: int, inputs: dict) -> dict:
    ds = open_dataset(root)
    info = {int(k): v for k, v in ds.models_info().items()}
    models = load_models(ds, sorted(info))
    coords = CoordCache(models, None)
    tmp = out.parent / f".{out.name}.tmp_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    summary = {p: {"images": 0, "instances": 0} for p in PARTS}
    targets = ds.targets(split)
    kept_targets = {p: [] for p in PARTS}
    try:
        shutil.copytree(root / "models", tmp / "models")
        camera = None
        if (root / "camera.json").is_file():
            shutil.copy2(root / "camera.json", tmp / "camera.json")
            camera = True
        for sd in ds.scenes(split):
            gt, gi, cams = ds.gt(sd), ds.gt_info(sd), ds.camera(sd)
            where = sd / "scene_gt.json"
            part_of = assign_frames([int(k) for k in gt], block, gap)
            bodies = {p: ({}, {}, {}) for p in PARTS}
            for k in sorted(gt, key=int):
                part = part_of.get(int(k))
                if part is None:
                    continue
                img = find_image(sd, "rgb", int(k))
                if img is None:
                    raise DatagenError(f"{sd / 'rgb'}: image {int(k):06d} missing, but {where} labels it")
                pix = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
                if pix is None:
                    raise DatagenError(f"{img}: not a readable image; replace it or drop its labels from {where}")
                shape = pix.shape[:2]
                if k not in gi or k not in cams or len(gi[k]) != len(gt[k]):
                    raise DatagenError(f"{sd}: image {k}: scene_gt.json, scene_gt_info.json and scene_camera.json "
                                       f"disagree (every labelled image needs an info entry per instance and a camera)")
                K, _ = camera_K(cams, k, sd / "scene_camera.json", (shape[1], shape[0]))
                if camera is None:  # a split shipped without camera.json: the first image's size and K
                    camera = {"cx": K[0, 2], "cy": K[1, 2], "fx": K[0, 0], "fy": K[1, 1], "width": shape[1],
                              "height": shape[0], "depth_scale": 1.0}
                    write_json_atomic(tmp / "camera.json", {k_: float(v) if k_[0] in "cf" else v
                                                            for k_, v in camera.items()})
                insts = []
                for n, g in enumerate(gt[k]):
                    R, t = label_pose(g, f"{where}: image {k} instance {n}")
                    box_of(gi[k][n], f"{sd / 'scene_gt_info.json'}: image {k} instance {n}")
                    o = _obj_id(g, f"{where}: image {k} instance {n}")
                    if o not in info:
                        raise DatagenError(f"{where}: image {k} instance {n}: obj_id {o} has no model in "
                                           f"{root / 'models'}; add it to models_info.json or drop the label")
                    insts.append((o, K, R, t))
                dst = tmp / part / sd.name
                for sub in ("rgb", "mask", "mask_visib"):
                    (dst / sub).mkdir(parents=True, exist_ok=True)
                os.symlink(img.resolve(), dst / "rgb" / img.name)  # the user's image, linked
                infos = []
                for n, ((o, K_, R, t), (tg, vis)) in enumerate(zip(insts, image_masks(coords, insts, shape))):
                    full, visib = full_image(tg.mask, tg, shape), full_image(vis, tg, shape)
                    for sub, m in (("mask", full), ("mask_visib", visib)):
                        cv2.imwrite(str(dst / sub / f"{int(k):06d}_{n:06d}.png"), m)
                    # the labels' pixel counts and boxes from these masks, as the BOP toolkit computes them (the
                    # silhouette beyond the image on its canvas); no depth, so no valid pixels
                    out_hits = cast_object(models[o].mesh, K_, R, t, shape, canvas=amodal_canvas(shape[1], shape[0]),
                                           outside_only=True)
                    infos.append(gt_info(full > 0, visib > 0, np.zeros(shape), (out_hits.xs, out_hits.ys)))
                g_out, i_out, c_out = bodies[part]
                g_out[k], i_out[k], c_out[k] = gt[k], infos, cams[k]
                summary[part]["images"] += 1
                summary[part]["instances"] += len(gt[k])
                if targets is not None:
                    kept_targets[part] += [t for t in targets if t["scene_id"] == int(sd.name) and t["im_id"] == int(k)]
            for part, (g_out, i_out, c_out) in bodies.items():
                if g_out:
                    for name, body in (("scene_gt.json", g_out), ("scene_gt_info.json", i_out),
                                       ("scene_camera.json", c_out)):
                        write_json_atomic(tmp / part / sd.name / name, body)
        for part in PARTS:
            if not summary[part]["images"]:
                raise DatagenError(f"{root / split}: too few frames for two parts with --block {block} and --gap "
                                   f"{gap}; lower --block")
            if targets is not None:
                write_json_atomic(targets_file(tmp, part), kept_targets[part])
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    write_json_atomic(record_path(out), {"stage": "real-split", "pending": True})
    replace_dir(tmp, out)
    write_json_atomic(record_path(out), {"stage": "real-split", "inputs": inputs, "summary": summary})
    return summary

