"""`datagen masks`: M0 / M4 / M8 marker masks for every image of a BOP split.

Everything is checked before anything is written (sizes, depth, marker positions); each scene's
mask folders are written to temporary folders and renamed into place, and `masks.json` at the
dataset root records the settings last.
"""
from __future__ import annotations

import os
import shutil
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..bop.dataset import DEPTHS, BopDataset, depth_folder, image_folder, mask_folders, open_dataset
from ..bop.reader import camera_K, check_dataset_camera, find_image, label_pose, read_depth_mm
from ..errors import DatagenError
from ..fileio import image_size, read_record_json, record_scope, write_record_json, write_image_atomic
from ..guard import (check_name, clean_stale, current_record, fingerprint, is_current, output_lock, publish_dir,
                     read_record)
from .positions import load_marker_file
from .masks import ELEMENTS, dilate, project_markers


@dataclass
class ImageJob:
    scene_dir: Path
    im_id: int
    K: np.ndarray
    depth_scale: float
    depth_path: Path
    image_path: Path
    centers: np.ndarray   # (M, 3) camera frame, mm
    radii: np.ndarray     # (M,)


# image_folder, depth_folder, mask_folders and DEPTHS live with the dataset handle (bop/dataset.py) and
# are imported here too, where the other stages have always found them


def plan_masks(dataset: Path | BopDataset, split: str, variant: str, markers_file: Path | None,
               depth: str = "exact") -> list[ImageJob]:
    """Read and check every input; raise a DatagenError naming the file before anything is written."""
    ds = open_dataset(dataset)
    dataset = ds.root
    check_dataset_camera(dataset, ds.file("camera.json") if ds.has_file("camera.json") else None)
    mf = load_marker_file(markers_file) if markers_file else None
    scenes = ds.scenes(split)
    if not scenes:
        raise DatagenError(f"{dataset / split}: no scene folders")
    jobs: list[ImageJob] = []
    seen_images, seen_objects, seen_scenes = set(), set(), set()
    for sd in scenes:
        cam_file = sd / "scene_camera.json"
        gt, cams = ds.gt(sd), ds.camera(sd)
        smarkers = None
        if mf is None:
            mfile = sd / "scene_markers.json"
            if not mfile.is_file():
                raise DatagenError(f"{mfile}: not found; datasets not rendered by datagen need --markers FILE "
                                   f"(see docs/markers-and-masks.md)")
            smarkers = ds.markers(sd)
        for im_key in sorted(gt, key=int):
            im_id = int(im_key)
            K, depth_scale = camera_K(cams, im_key, cam_file)
            img = find_image(sd, image_folder(sd, variant), im_id)
            if img is None:
                raise DatagenError(f"{sd / image_folder(sd, variant)}: image {im_id:06d} missing")
            dpath = find_image(sd, depth_folder(sd, variant, depth), im_id)
            if dpath is None:
                hint = " (--depth sensor needs a render with sensor.depth: kinect_azure or stereo)" if depth == "sensor" else ""
                raise DatagenError(f"{sd / depth_folder(sd, variant, depth)}: depth {im_id:06d} missing; the depth "
                                   f"image is needed to test marker visibility{hint}")
            if mf is None:
                try:
                    lst = smarkers[im_key][variant]
                except KeyError:
                    raise DatagenError(f"{sd / 'scene_markers.json'}: image {im_key} has no '{variant}' markers")
                centers = np.array([m["center_cam"] for m in lst], float).reshape(-1, 3)
                radii = np.array([m["radius"] for m in lst], float)
            else:
                centers, radii = _file_markers(mf, markers_file, sd, im_key, gt[im_key], cams[im_key], cam_file,
                                               seen_objects, seen_scenes, seen_images)
            if not np.all(np.isfinite(centers)):
                raise DatagenError(f"{sd}: image {im_key}: marker positions are not finite")
            jobs.append(ImageJob(sd, im_id, K, depth_scale, dpath, img, centers, radii))
    if mf is not None:
        scene_names = {str(int(sd.name)) for sd in scenes}
        all_images = {f"{int(j.scene_dir.name)}/{j.im_id}" for j in jobs}
        for key in mf.images:
            s, _, i = key.partition("/")
            if not (s.isdigit() and i.isdigit()) or f"{int(s)}/{int(i)}" not in all_images:
                raise DatagenError(f"{markers_file}: images entry '{key}' names no image of {dataset / split} "
                                   f"(keys are '<scene_id>/<im_id>')")
        for key in mf.scenes:
            if not key.isdigit() or str(int(key)) not in scene_names:
                raise DatagenError(f"{markers_file}: scenes entry '{key}' names no scene of {dataset / split}")
        for key in mf.objects:
            if key not in seen_objects:
                raise DatagenError(f"{markers_file}: objects entry '{key}' is no obj_id in any scene_gt.json of "
                                   f"{dataset / split}")
    return jobs


def _file_markers(mf, mfile, sd, im_key, gts, cam, cam_file, seen_objects, seen_scenes, seen_images):
    scene_key = str(int(sd.name))
    if mf.frame == "object":
        centers = []
        for n, g in enumerate(gts):
            oid = str(g["obj_id"])
            seen_objects.add(oid)
            pts = mf.objects.get(oid)
            if pts:
                R, t = label_pose(g, f"{sd / 'scene_gt.json'}: image {im_key} instance {n}")
                centers += list(np.asarray(pts, float) @ R.T + t)
        centers = np.array(centers, float).reshape(-1, 3)
    else:
        pts = mf.images.get(f"{scene_key}/{int(im_key)}", mf.scenes.get(scene_key, []))
        R, t = label_pose(cam, f"{cam_file}: image {im_key} (world-frame markers need the camera pose)",
                          "cam_R_w2c", "cam_t_w2c")
        centers = np.asarray(pts, float).reshape(-1, 3) @ R.T + t
    return centers, np.full(len(centers), mf.radius)


STAGE = "masks"


def _scene_inputs(ds: BopDataset, sd: Path, sjobs: list[ImageJob], markers_file: Path | None) -> str:
    files = [sd / "scene_gt.json", sd / "scene_camera.json"] + ([] if markers_file else [sd / "scene_markers.json"])
    return ds.fingerprint(*files, *sorted({j.depth_path.parent for j in sjobs}))


def scene_masks_current(sd: Path, folders: list[str], options: dict, inputs: str | None = None) -> bool:
    """True when every mask folder of the scene was made with `options` (and, if given, these inputs)."""
    return all(is_current(sd / f, STAGE, options, inputs) for f in folders)


def _replaceable(sd: Path, f: str, made_here_before: bool) -> bool:
    """An existing mask folder may be replaced only when it is an output of this stage: it has its
    record, or (made before records existed) masks.json lists masks of this variant."""
    p = sd / f
    if not p.exists():
        return True
    r = read_record(p)
    return r.get("stage") == STAGE if r is not None else made_here_before


def mask_options(variant: str, split: str, dilations, element: str = "cross", depth_tol_rel: float = 0.5,
                 markers_file: Path | None = None, depth: str = "exact") -> dict:
    """The options a scene's masks are made with (recorded, and compared on every rerun)."""
    options = {"variant": variant, "split": split, "dilations": sorted({int(d) for d in dilations}),
               "element": element, "depth_tol_rel": depth_tol_rel,
               "markers_source": str(Path(markers_file).resolve()) if markers_file else "scene_markers.json",
               "markers_file": fingerprint(Path(markers_file)) if markers_file else None}
    if depth != "exact":  # recorded only when set: masks made before the option stay current
        options["depth"] = depth
    return options


def check_mask_folders(dataset: Path | BopDataset, split: str, variant: str, dilations) -> None:
    """Refuse (before anything is written) when a mask folder to be made exists and is not this stage's."""
    ds = open_dataset(dataset)
    path = ds.root / "masks.json"
    made_here = path.is_file() and f"{split}/{variant}" in read_record_json(path)
    for sd in ds.scenes(split):
        for f in mask_folders(variant, sorted({int(d) for d in dilations})):
            if not _replaceable(sd, f, made_here):
                raise DatagenError(f"{sd / f}: exists and was not written by `datagen masks`; it is never "
                                   f"overwritten: move it away, or use another --variant")


@record_scope()
def make_masks(dataset: Path | BopDataset, split: str = "train_pbr", variant: str = "marker", dilations=(4, 8),
               element: str = "cross", markers_file: Path | None = None, depth_tol_rel: float = 0.5,
               progress: bool = True, depth: str = "exact") -> dict:
    """Masks for every image; scenes already made with the same options and inputs are kept (resume),
    scenes made with other options are rebuilt; the settings go to masks.json when all are done.
    `dataset`: a folder, or the BopDataset handle a caller has open on it (its scenes and labels)."""
    check_name(variant, "--variant")
    check_name(split, "--split")
    if element not in ELEMENTS:
        raise DatagenError(f"--element must be one of {list(ELEMENTS)}, got '{element}'")
    dilations = sorted({int(d) for d in dilations})
    if any(d < 0 for d in dilations):
        raise DatagenError(f"--dilations must be non-negative, got {dilations}")
    if not (depth_tol_rel >= 0 and np.isfinite(depth_tol_rel)):
        raise DatagenError(f"--depth-tol-rel must be a finite number >= 0, got {depth_tol_rel}")
    if depth not in DEPTHS:
        raise DatagenError(f"--depth must be one of {list(DEPTHS)}, got '{depth}'")
    ds = open_dataset(dataset)
    ds.check_root()
    with output_lock(ds.root):
        return _make_masks_locked(ds, split, variant, dilations, element, markers_file, depth_tol_rel, progress,
                                  depth)


def _make_masks_locked(ds, split, variant, dilations, element, markers_file, depth_tol_rel, progress,
                       depth="exact") -> dict:
    dataset = ds.root
    clean_stale(dataset, (".*.tmp", f"{split}/*/.mask_{variant}_*.tmp_*", f"{split}/*/.mask_{variant}_*.old_*",
                          f"{split}/*/.*.datagen.json.*.tmp"))
    jobs = plan_masks(ds, split, variant, markers_file, depth)
    # sizes: image, depth must agree (checked before writing anything)
    for j in jobs:
        (iw, ih), (dw, dh) = image_size(j.image_path), image_size(j.depth_path)
        if (iw, ih) != (dw, dh):
            raise DatagenError(f"{j.depth_path}: depth is {dw}x{dh} but the image {j.image_path} is {iw}x{ih}")
    from tqdm import tqdm
    folders = mask_folders(variant, dilations)
    options = mask_options(variant, split, dilations, element, depth_tol_rel, markers_file, depth)
    by_scene: dict[Path, list[ImageJob]] = {}
    for j in jobs:
        by_scene.setdefault(j.scene_dir, []).append(j)
    path = dataset / "masks.json"
    key = f"{split}/{variant}"
    existing = read_record_json(path) if path.is_file() else {}
    old = existing.get(key) or {}
    check_mask_folders(ds, split, variant, dilations)
    if old.get("options") != options or not old.get("complete"):
        # the dataset-level record says "incomplete" until every scene is made with these options
        existing[key] = {"options": options, "complete": False, "folders": folders}
        write_record_json(path, existing)
    stats = {"images": 0, "markers": 0, "mask_px": {f: 0 for f in folders}}
    made = 0
    for sd, sjobs in tqdm(by_scene.items(), desc=f"masks {variant}", unit="scene", disable=not progress,
                          file=sys.stderr):
        inputs = _scene_inputs(ds, sd, sjobs, markers_file)
        px = _current_px(sd, folders, options, inputs)
        if px is None:
            px = _write_scene_masks(sd, sjobs, folders, dilations, element, depth_tol_rel, options, inputs)
            made += 1
        for f in folders:
            stats["mask_px"][f] += px[f]
        stats["images"] += len(sjobs)
        stats["markers"] += sum(len(j.centers) for j in sjobs)
    record = {"variant": variant, "split": split, "dilations": dilations, "element": element,
              "folders": folders, "depth_tolerance": f"{depth_tol_rel} * radius + depth_scale",
              "depth_tol_rel": depth_tol_rel, "markers_source": options["markers_source"],
              "depth": depth, "options": options, "complete": True, "scenes_made": made, **stats}
    existing = read_record_json(path) if path.is_file() else {}
    existing[key] = record
    write_record_json(path, existing)
    return record


def _current_px(sd: Path, folders: list[str], options: dict, inputs: str) -> dict | None:
    """The mask pixel counts of each folder when every mask folder of the scene is current (its record
    read once, for both), else None (the scene is to be made)."""
    px = {}
    for f in folders:
        r = current_record(sd / f, STAGE, options, inputs)
        if r is None:
            return None
        px[f] = r["px"]
    return px


def _write_scene_masks(sd, sjobs, folders, dilations, element, depth_tol_rel, options, inputs) -> dict:
    """One scene's mask folders: written to temporary folders, each with its record, then moved into place;
    returns each folder's mask pixel count (as its record says)."""
    tmp = {f: sd / f".{f}.tmp_{os.getpid()}" for f in folders}
    px = {f: 0 for f in folders}
    for p in tmp.values():
        shutil.rmtree(p, ignore_errors=True)
        p.mkdir()
    try:
        for j in sjobs:
            depth = read_depth_mm(j.depth_path, j.depth_scale)
            m0, _ = project_markers(j.K, j.centers, j.radii, depth, j.depth_scale, depth_tol_rel)
            masks = [m0] + [dilate(m0, n, element) for n in dilations]
            for f, m in zip(folders, masks):
                write_image_atomic(tmp[f] / f"{j.im_id:06d}.png", m.astype(np.uint8) * 255)
                px[f] += int(m.sum())
        for f in folders:
            publish_dir(tmp[f], sd / f, {"stage": STAGE, "options": options, "inputs": inputs, "px": px[f]})
    finally:
        for p in tmp.values():
            shutil.rmtree(p, ignore_errors=True)
    return px


def load_masks_record(dataset: Path, split: str, variant: str) -> dict:
    path = Path(dataset) / "masks.json"
    rec = read_record_json(path).get(f"{split}/{variant}") if path.is_file() else None
    if rec is None:
        raise DatagenError(f"{path}: no masks for {split}/{variant}; run `datagen masks {dataset} --variant "
                           f"{variant}` first")
    if not rec.get("complete", True):
        raise DatagenError(f"{path}: the masks of {split}/{variant} are incomplete (an interrupted `datagen masks`); "
                           f"rerun it to finish them")
    return rec
