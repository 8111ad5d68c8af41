"""Planning a capture: every input (model, images, depth, markers, transform or observations) read and
checked before anything is written, so a bad input fails with nothing on disk changed."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import DatagenError
from ..fileio import image_size
from ..markers.positions import MarkerFile, load_marker_file
from .cameras import NewCamera, choose_cameras
from .colmap import DEPTH_SUFFIXES, CaptureImage, _bin_depth_size, find_depth, model_file, read_model
from .similarity import Similarity, fit_similarity, load_similarity


@dataclass
class Plan:
    model: Path
    images_dir: Path
    recon: object
    images: list[CaptureImage]
    skipped: list[str]
    new_cams: dict[int, NewCamera]
    camera_mode: str                                      # the mode that chose new_cams ('auto' resolved)
    sim: Similarity
    markers_file: Path
    markers: MarkerFile
    world_scenes: list[list[float]]                       # output frame, mm
    world_images: dict[str, list[list[float]]] = field(default_factory=dict)


def _load_markers(path: Path) -> MarkerFile:
    mf = load_marker_file(path)
    if mf.frame != "world":
        raise DatagenError(f"{path}: field 'frame' is '{mf.frame}'; `datagen capture` needs world-frame markers "
                           f"(a motion-capture export, mm): {{\"frame\": \"world\", \"scenes\": {{\"0\": [[x, y, z], "
                           f"...]}}}}")
    bad = [k for k in mf.scenes if k != "0"]
    if bad:
        raise DatagenError(f"{path}: field 'scenes' has key '{bad[0]}'; a capture is one scene: put its static "
                           f"markers under 'scenes': {{\"0\": [...]}}")
    return mf


def _image_key(key: str, by_name: dict[str, CaptureImage], by_id: dict[int, CaptureImage], path: Path
               ) -> CaptureImage:
    if key in by_name:
        return by_name[key]
    s, _, i = key.partition("/")
    if s == "0" and i.isdigit() and int(i) in by_id:
        return by_id[int(i)]
    raise DatagenError(f"{path}: field 'images' key '{key}' names no registered image of the model; use the "
                       f"COLMAP image name (e.g. '{next(iter(by_name))}') or '0/<im_id>'")


def plan_capture(model, images_dir, markers, transform=None, observations=None, depth=None,
                 new_camera_mode="auto", blank_pixels=0.0, max_image_size=-1, fit_max_rms_mm=10.0) -> Plan:
    model, images_dir, markers = Path(model), Path(images_dir), Path(markers)
    recon = read_model(model)
    images_file, cameras_file = model_file(model, "images"), model_file(model, "cameras")
    if recon.num_images() == 0:
        raise DatagenError(f"{images_file}: the COLMAP model {model} has no images (field 'images' is empty); "
                           f"give the model of a finished reconstruction (e.g. sparse/0 after `colmap mapper`)")
    if not images_dir.is_dir():
        raise DatagenError(f"{images_dir}: --images folder not found; give the folder the reconstruction was made "
                           f"from (COLMAP's --image_path)")
    registered, skipped = [], []
    for iid in sorted(recon.images):
        im = recon.images[iid]
        (registered if im.has_pose else skipped).append(im)
    if not registered:
        raise DatagenError(f"{images_file}: none of the {len(skipped)} images of {model} has a pose (field "
                           f"'images': no registered image); give the model of a finished reconstruction")
    registered.sort(key=lambda im: im.name)
    cams, users, plan_images = {}, {}, []
    for im_id, im in enumerate(registered):
        path = images_dir / im.name
        if not path.is_file():
            raise DatagenError(f"{path}: image missing on disk (field 'name' of image {im.image_id} in "
                               f"{images_file}); pass --images the folder the reconstruction was made from "
                               f"(COLMAP's --image_path)")
        cam = recon.cameras[im.camera_id]
        if im.camera_id not in cams:
            cams[im.camera_id], users[im.camera_id] = cam, f"image '{im.name}'"
        w, h = image_size(path)
        if (w, h) != (cam.width, cam.height):
            raise DatagenError(f"{path}: image is {w}x{h} but camera {im.camera_id} in {cameras_file} (fields width, "
                               f"height) is {cam.width}x{cam.height}; give the images the model was made from")
        T = np.asarray(im.cam_from_world().matrix(), float)
        plan_images.append(CaptureImage(im_id, im.image_id, im.name, im.camera_id, path, T[:, :3], T[:, 3]))
    new_cams, camera_mode = choose_cameras(cams, users, new_camera_mode, blank_pixels, max_image_size, cameras_file)
    if depth is not None:
        depth = Path(depth)
        if not depth.is_dir():
            raise DatagenError(f"{depth}: --depth folder not found")
        for ci in plan_images:
            p = find_depth(depth, ci.name)
            if p is None:
                raise DatagenError(f"{depth}: no depth map for image '{ci.name}' (looked for "
                                   f"{', '.join(ci.name + s for s in DEPTH_SUFFIXES)} and "
                                   f"{Path(ci.name).with_suffix('.png')}); give every image a depth map or leave "
                                   f"out --depth")
            size = _bin_depth_size(p) if p.suffix == ".bin" else image_size(p)
            cam = cams[ci.camera_id]
            if size != (cam.width, cam.height):
                raise DatagenError(f"{p}: depth is {size[0]}x{size[1]} but image '{ci.name}' is {cam.width}x"
                                   f"{cam.height}; depth maps must be aligned with the input images (for COLMAP's "
                                   f"dense depth, give the dense workspace's sparse/ and images/)")
            ci.depth_path = p
    mf = _load_markers(markers)
    by_name = {ci.name: ci for ci in plan_images}
    by_id = {ci.im_id: ci for ci in plan_images}
    static_mm = np.asarray(mf.scenes.get("0", []), float).reshape(-1, 3)
    per_image = {_image_key(k, by_name, by_id, markers).im_id: np.asarray(v, float).reshape(-1, 3)
                 for k, v in mf.images.items()}
    if transform is not None:
        sim = load_similarity(Path(transform))
    else:
        if len(static_mm) < 3:
            raise DatagenError(f"{markers}: field 'scenes' '0' holds {len(static_mm)} marker(s); fitting the "
                               f"similarity from --observations needs 3 or more static markers")
        sim = fit_similarity(Path(observations), static_mm, by_name, cams, markers, fit_max_rms_mm)
    _check_in_front(sim, static_mm, per_image, plan_images, markers, model)
    world_static = (sim.apply(static_mm) / sim.scale).tolist() if len(static_mm) else []
    world_images = {f"0/{i}": (sim.apply(v) / sim.scale).tolist() for i, v in sorted(per_image.items())}
    return Plan(model, images_dir, recon, plan_images, [im.name for im in skipped], new_cams, camera_mode, sim,
                markers, mf, world_static, world_images)


def _check_in_front(sim: Similarity, static_mm, per_image, images: list[CaptureImage], markers: Path, model: Path):
    """A marker behind every camera means the transform is wrong (inverted, transposed, mm vs m)."""
    fields = "'scale', 'rotation', 'translation'" if sim.source == "given" else "(fitted from 'images')"
    hint = ("check that it maps motion-capture mm to COLMAP's world (x_colmap = scale * R @ x_mm + t), not the "
            "inverse, and that 'rotation' is not transposed")
    if len(static_mm):
        pc = sim.apply(static_mm)
        z = np.stack([pc @ im.R_cw[2] + im.t_cw[2] for im in images], 1)   # (markers, images)
        for j in np.flatnonzero(~(z > 0).any(1)):
            raise DatagenError(f"{sim.file}: fields {fields} put marker {j} of {markers} (scenes '0', at "
                               f"{np.round(static_mm[j], 1).tolist()} mm) behind every camera of {model} (z <= 0 "
                               f"in all {len(images)} images); {hint}")
    if per_image:
        by_id = {im.im_id: im for im in images}
        if not any(((sim.apply(v) @ by_id[i].R_cw[2] + by_id[i].t_cw[2]) > 0).any() for i, v in per_image.items()):
            raise DatagenError(f"{sim.file}: fields {fields} put every marker of {markers} field 'images' behind "
                               f"its camera; {hint}")
