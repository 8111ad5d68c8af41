"""Writing a capture as one BOP scene: undistorted images and depth, poses in mm, the markers in the
output world frame, and capture.json last, so an interrupted run is never taken as done and a rerun with
the same options and unchanged inputs does nothing (`capture_dataset`, the stage's entry point)."""
from __future__ import annotations

import json
import math
import os
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

from ..errors import DatagenError
from ..fileio import read_image, write_image_atomic, write_json_atomic
from ..guard import LOCK, check_out, clean_stale, fingerprint, output_lock, replace_dir
from .cameras import INTERPOLATIONS, NEW_CAMERAS, blank_fraction, undistortion_maps
from .colmap import read_depth_input
from .plan import Plan, plan_capture

STAGE = "capture"
RECORD = "capture.json"
SPLIT = "train_pbr"
SCENE = "000000"
MODELS_INFO = "models/models_info.json"


def _options(model, images_dir, markers, transform, observations, depth, input_depth_scale, depth_scale,
             new_camera_mode, blank_pixels, max_image_size, interpolation, fit_max_rms_mm) -> dict:
    r = lambda p: str(Path(p).resolve()) if p is not None else None  # noqa: E731
    return {"model": r(model), "images": r(images_dir), "markers": r(markers), "transform": r(transform),
            "observations": r(observations), "depth": r(depth), "input_depth_scale": input_depth_scale,
            "depth_scale": depth_scale, "new_camera": new_camera_mode, "blank_pixels": blank_pixels,
            "max_image_size": max_image_size, "interpolation": interpolation, "fit_max_rms_mm": fit_max_rms_mm}


def _read_record(out: Path) -> dict | None:
    try:
        r = json.loads((out / RECORD).read_text())
        return r if isinstance(r, dict) else None
    except (OSError, ValueError):
        return None


def _check_output(out: Path) -> dict | None:
    """An output folder is new, empty, or an earlier capture (never another dataset)."""
    if not out.exists():
        return None
    rec = _read_record(out)
    if rec is not None and rec.get("stage") == STAGE:
        return rec
    if any(p.name != LOCK for p in out.iterdir()):
        raise DatagenError(f"--out {out}: exists and was not written by `datagen capture` (no {RECORD} of this "
                           f"stage); it is never overwritten: choose a new or empty folder")
    return None


def _outputs(out: Path) -> list[Path]:
    sd = out / SPLIT / SCENE
    return [out / "camera.json", out / "markers_world.json", out / "similarity.json", out / MODELS_INFO,
            sd / "rgb", sd / "depth",
            sd / "scene_camera.json", sd / "scene_gt.json", sd / "scene_gt_info.json"]


def _inputs(plan: Plan, observations, transform) -> str:
    files = [plan.model, *(ci.path for ci in plan.images), *(ci.depth_path for ci in plan.images if ci.depth_path),
             plan.markers_file] + [Path(p) for p in (transform, observations) if p is not None]
    return fingerprint(*files)


def capture_dataset(model, images, out, markers, transform=None, observations=None, depth=None,
                    input_depth_scale: float = 1.0, depth_scale: float = 0.1, new_camera: str = "auto",
                    blank_pixels: float = 0.0, max_image_size: int = -1, interpolation: str = "linear",
                    fit_max_rms_mm: float = 10.0, progress: bool = True) -> dict:
    """Undistort a COLMAP reconstruction's images (and depth) to pinhole and write them as one BOP scene
    with world-to-camera poses in mm and the markers in that world frame. Returns the record
    (capture.json). A rerun with the same options and unchanged inputs does nothing."""
    if (transform is None) == (observations is None):
        raise DatagenError("give exactly one of --transform FILE (the similarity from motion-capture mm to COLMAP's "
                           "world) and --observations FILE (marker pixels to fit it from)")
    if new_camera not in NEW_CAMERAS:
        raise DatagenError(f"--new-camera must be one of {list(NEW_CAMERAS)}, got '{new_camera}'")
    if interpolation not in INTERPOLATIONS:
        raise DatagenError(f"--interpolation must be one of {list(INTERPOLATIONS)}, got '{interpolation}'")
    for name, v in (("--depth-scale", depth_scale), ("--input-depth-scale", input_depth_scale),
                    ("--fit-max-rms", fit_max_rms_mm)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
            raise DatagenError(f"{name} must be a finite number > 0, got {v!r}")
    if not (math.isfinite(blank_pixels) and 0 <= blank_pixels <= 1):
        raise DatagenError(f"--blank-pixels must be between 0 and 1, got {blank_pixels!r}")
    out = check_out(out, "--out", inputs=tuple(Path(p) for p in (model, images, depth) if p is not None))
    _check_output(out)
    plan = plan_capture(model, images, markers, transform, observations, depth, new_camera, blank_pixels,
                        max_image_size, fit_max_rms_mm)
    options = _options(model, images, markers, transform, observations, depth, input_depth_scale, depth_scale,
                       new_camera, blank_pixels, max_image_size, interpolation, fit_max_rms_mm)
    inputs = _inputs(plan, observations, transform)
    with output_lock(out):
        rec = _check_output(out)   # again, under the lock
        if (rec is not None and rec.get("complete") and rec.get("options") == options
                and rec.get("inputs") == inputs and rec.get("output") == fingerprint(*_outputs(out))):
            return {**rec, "made": False}
        clean_stale(out, (".capture.tmp_*", ".*.tmp", f"{SPLIT}/{SCENE}/.rgb.old_*", f"{SPLIT}/{SCENE}/.depth.old_*",
                          f"{SPLIT}/{SCENE}/.*.tmp"))
        return _write(plan, out, options, inputs, input_depth_scale, depth_scale, interpolation, progress)


def _write(plan: Plan, out: Path, options, inputs, input_depth_scale, depth_scale, interpolation, progress) -> dict:
    from tqdm import tqdm
    tmp = out / f".capture.tmp_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    (tmp / "rgb").mkdir(parents=True)
    (tmp / "depth").mkdir()
    s = plan.sim.scale
    maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}   # the last camera's only (one camera per image is common)
    blank: dict[int, float] = {}
    scene_camera, scene_gt, listing = {}, {}, []
    try:
        for ci in tqdm(plan.images, desc="capture", unit="image", disable=not progress, file=sys.stderr):
            cam, nc = plan.recon.cameras[ci.camera_id], plan.new_cams[ci.camera_id]
            if ci.camera_id not in maps:
                maps = {ci.camera_id: undistortion_maps(cam, nc)}
                blank[ci.camera_id] = blank_fraction(cam, *maps[ci.camera_id])
            mx, my = maps[ci.camera_id]
            img = read_image(ci.path)
            rgb = cv2.remap(img, mx, my, INTERPOLATIONS[interpolation], borderMode=cv2.BORDER_CONSTANT, borderValue=0)
            write_image_atomic(tmp / "rgb" / f"{ci.im_id:06d}.png", rgb)
            if ci.depth_path is not None:
                d = read_depth_input(ci.depth_path, s, input_depth_scale)
                d = cv2.remap(d, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
                q = np.round(d.astype(np.float64) / depth_scale)
                if q.max(initial=0) > 65535:
                    raise DatagenError(f"{ci.depth_path}: depth up to {d.max():.0f} mm does not fit uint16 with "
                                       f"--depth-scale {depth_scale} (max {65535 * depth_scale:.0f} mm); give a "
                                       f"larger --depth-scale" + (" (or check --input-depth-scale)"
                                                                  if ci.depth_path.suffix == ".png" else ""))
                dq = q.astype(np.uint16)
            else:
                dq = np.zeros((nc.height, nc.width), np.uint16)
            write_image_atomic(tmp / "depth" / f"{ci.im_id:06d}.png", dq)
            scene_camera[str(ci.im_id)] = {"cam_K": nc.K.reshape(-1).tolist(), "depth_scale": depth_scale,
                                           "cam_R_w2c": ci.R_cw.reshape(-1).tolist(),
                                           "cam_t_w2c": (ci.t_cw / s).tolist()}
            scene_gt[str(ci.im_id)] = []
            listing.append({"im_id": ci.im_id, "name": ci.name, "image_id": ci.image_id, "camera_id": ci.camera_id,
                            "depth": str(ci.depth_path) if ci.depth_path else None})
        first = plan.new_cams[plan.images[0].camera_id]
        camera = {"cx": first.K[0, 2], "cy": first.K[1, 2], "fx": first.K[0, 0], "fy": first.K[1, 1],
                  "width": first.width, "height": first.height, "depth_scale": depth_scale}
        mk = {"frame": "world", "radius": plan.markers.radius}
        if plan.world_scenes:
            mk["scenes"] = {"0": plan.world_scenes}
        if plan.world_images:
            mk["images"] = plan.world_images
        cameras = {str(cid): {"model": plan.recon.cameras[cid].model.name,
                              "params": np.asarray(plan.recon.cameras[cid].params).tolist(),
                              "width": plan.recon.cameras[cid].width, "height": plan.recon.cameras[cid].height,
                              "pinhole_K": nc.K.reshape(-1).tolist(), "pinhole_width": nc.width,
                              "pinhole_height": nc.height, "blank_fraction": blank[cid]}
                   for cid, nc in plan.new_cams.items()}
        sd = out / SPLIT / SCENE
        sd.mkdir(parents=True, exist_ok=True)
        base = {"stage": STAGE, "options": options, "inputs": inputs}
        write_json_atomic(out / RECORD, {**base, "complete": False})   # never taken as done while replacing
        replace_dir(tmp / "rgb", sd / "rgb")
        replace_dir(tmp / "depth", sd / "depth")
        write_json_atomic(sd / "scene_camera.json", scene_camera)
        write_json_atomic(sd / "scene_gt.json", scene_gt)
        write_json_atomic(sd / "scene_gt_info.json", scene_gt)
        write_json_atomic(out / "camera.json", camera)
        (out / MODELS_INFO).parent.mkdir(exist_ok=True)
        write_json_atomic(out / MODELS_INFO, {})     # a COLMAP model holds no objects: no object models
        write_json_atomic(out / "markers_world.json", mk)
        write_json_atomic(out / "similarity.json", {k: v for k, v in plan.sim.to_json().items()
                                                    if k in ("scale", "rotation", "translation", "maps")})
        record = {**base, "complete": True, "frame": "COLMAP world in mm: x_mm = x_colmap / scale; cam_t_w2c = "
                  "t_cam_from_world / scale", "similarity": plan.sim.to_json(), "new_camera": plan.camera_mode,
                  "cameras": cameras,
                  "images": listing, "skipped_unregistered": plan.skipped, "depth": options["depth"] is not None,
                  "markers": {"static": len(plan.world_scenes), "per_image_entries": len(plan.world_images),
                              "radius": plan.markers.radius},
                  "output": fingerprint(*_outputs(out))}
        write_json_atomic(out / RECORD, record)
        return {**record, "made": True}
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
