"""Rendering a dataset: scenes in order, each written to a temporary folder and renamed when whole.

A scene folder that exists is complete; re-running the same command skips it. Seeds come from
(recipe seed, split, scene id) only, so an interrupted and resumed run equals an uninterrupted one.
"""
from __future__ import annotations

import contextlib
import itertools
import json
import logging
import os
import resource
import shutil
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import yaml
from pydantic import ValidationError

from ..bop.reader import camera_json_intrinsics
from ..bop.writer import camera_json, targets_file, test_targets, write_models
from ..contact import contact_sheet
from .. import interrupt
from ..errors import DatagenError
from ..fileio import check_writable_dir, dumps_json, read_json, write_bytes_atomic, write_image_atomic, \
    write_json_atomic
from ..geometry import Intrinsics, intrinsics_problem, invert_pose, make_pose
from ..guard import check_out, clean_stale, output_lock, replace_dir, write_content_record
from ..labels import amodal_canvas, bbox_projected, depth_to_png, group_non_overlapping, gt_info
from ..markers.influence import PAD_PX, camera_lights, influence_region, region_boxes
from ..markers.placement import Obstacle, sample_markers_on_host, sphere_is_free
from ..objects import ObjectLibrary
from ..raycast import cast_object
from ..recipe import Recipe, format_errors, load_recipe
from ..scene import SPLITS, cycles_view_seed, sample_camera, sample_scene, scene_rngs, uniform
from ..sensors import balanced, coc_px, compress, draw_camera, expose, grey_world, metered, metered_ev, sensor_depth

log = logging.getLogger("datagen.render")
VARIANTS = ("marker", "markeraug")


@contextlib.contextmanager
def quiet_stdout():
    """Silence Blender's per-frame chatter on fd 1 (it bypasses sys.stdout)."""
    sys.stdout.flush()
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    try:
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def resolve_intrinsics(recipe: Recipe, resolution: tuple[int, int] | None = None) -> Intrinsics:
    r = recipe.render
    if r.camera_json is not None:
        intr = camera_json_intrinsics(r.camera_json)
    elif r.intrinsics is not None:
        i = r.intrinsics
        intr = Intrinsics(i.fx, i.fy, i.cx, i.cy, *r.resolution)
    else:
        intr = Intrinsics.from_fov(r.hfov_deg, *r.resolution)
    if resolution is not None and tuple(resolution) != (intr.width, intr.height):
        if not all(isinstance(x, int) and 8 <= x <= 8192 for x in resolution):
            raise DatagenError(f"--resolution {resolution[0]}x{resolution[1]}: width and height must be in 8..8192")
        intr = intr.scaled(*resolution)
    where = r.camera_json or "the recipe's render section"
    if not (8 <= intr.width <= 8192 and 8 <= intr.height <= 8192):
        raise DatagenError(f"{where}: image size {intr.width}x{intr.height} must be in 8..8192 per side")
    problem = intrinsics_problem(intr.fx, intr.fy, intr.cx, intr.cy, intr.width, intr.height)
    if problem:
        raise DatagenError(f"{where}: intrinsics {problem}" + (f" (at --resolution {intr.width}x{intr.height})"
                                                              if resolution is not None else ""))
    return intr


def scene_complete(folder: Path) -> bool:
    """A scene folder is complete when its timings, written last inside the temporary folder, are there."""
    return (folder / "scene_timings.json").is_file()


def _recipe_file(out: Path, split: str) -> Path:
    return out / ("recipe.yaml" if split == "train_pbr" else f"recipe_{split}.yaml")


def _prepare_root(out: Path, recipe: Recipe, split: str, intr: Intrinsics, library: ObjectLibrary,
                  target_ids: list[int]) -> None:
    """Write (or check) the dataset-level files; refuse to mix recipes in one folder."""
    check_writable_dir(out)
    rfile = _recipe_file(out, split)
    body = recipe.model_dump(mode="json")
    body_cmp = {k: v for k, v in body.items() if k != "scenes"}  # more scenes may be added later
    body_cmp["render"] = {k: v for k, v in body_cmp["render"].items() if k != "device"}  # a run option
    # files left by a run that failed before its first scene bind nothing: the corrected command may replace them
    split_done = any(scene_complete(sd) for sd in (out / split).glob("*"))
    any_done = split_done or any(scene_complete(sd) for sd in out.glob("*/*"))
    keep = False  # an equivalent recipe file is left as written: what was built from it stays valid
    if rfile.is_file() and split_done:
        old = yaml.safe_load(rfile.read_text()) or {}
        old = _migrate(old)
        try:  # fields added to the recipe since that render read as their defaults
            old = type(recipe).model_validate(old).model_dump(mode="json")
        except Exception:
            pass  # compared as written: any difference is reported below
        old.get("render", {}).pop("device", None)
        keep = old == {**body, "render": body_cmp["render"]}
        old.pop("scenes", None)
        if old != body_cmp:
            diff = _differing(old, body_cmp)
            raise DatagenError(f"{rfile}: {out} was rendered from a different recipe (fields differing: "
                               f"{', '.join(diff)}); use a new --out, or the same recipe and options to resume")
    cam = camera_json(intr, recipe.output.depth_scale)
    cfile = out / "camera.json"
    if any_done and cfile.is_file() and read_json(cfile) != json_roundtrip(cam):
        raise DatagenError(f"{cfile}: the folder holds another camera ({read_json(cfile)}); use a new --out")
    if not keep:
        write_bytes_atomic(rfile, yaml.safe_dump(body, sort_keys=False).encode())
    write_json_atomic(cfile, cam)
    write_models(library, target_ids, out / "models")


def _differing(a: dict, b: dict, prefix: str = "") -> list[str]:
    """Dotted names of the fields that differ between two recipe bodies."""
    out = []
    for k in sorted(set(a) | set(b)):
        x, y = a.get(k), b.get(k)
        if isinstance(x, dict) and isinstance(y, dict):
            out += _differing(x, y, f"{prefix}{k}.")
        elif x != y:
            out.append(f"{prefix}{k}")
    return out


def _migrate(old: dict) -> dict:
    """A recipe written by an older version, as this version reads it: renders from before
    `render.twins` rendered every twin in full (or in a box, `twin_margin_px`, which stays a difference),
    before `markers.indirect` every ray saw the markers, before `markers.bounce_shadows` markers seen by
    shadow rays shadowed every vertex's, before `render.denoise_prefilter` a denoiser's guides were
    prefiltered accurately (without a denoiser the field changes nothing), before `room.style` rooms
    were randomised, and before `cameras.min_clearance_mm` a camera could stand against an object, and before
    `sensor.rgb.auto_exposure` the realistic camera model metered nothing."""
    room = old.get("room")
    if isinstance(room, dict) and "style" not in room:  # before room.style every room was randomised
        old = {**old, "room": {**room, "style": "randomised"}}
    m = old.get("markers")
    if isinstance(m, dict) and "indirect" not in m:  # markers were seen by every ray
        m = {**m, "indirect": True}
        old = {**old, "markers": m}
    if isinstance(m, dict) and "bounce_shadows" not in m:  # shadow rays of every vertex saw them
        old = {**old, "markers": {**m, "bounce_shadows": not m.get("indirect", False)}}
    rgb = (old.get("sensor") or {}).get("rgb")
    if isinstance(rgb, dict) and rgb.get("model") == "realistic" and "auto_exposure" not in rgb:
        old = {**old, "sensor": {**old["sensor"], "rgb": {**rgb, "auto_exposure": False}}}  # no metering then
    c = old.get("cameras")
    if isinstance(c, dict) and "min_clearance_mm" not in c:  # cameras kept no distance from the objects
        old = {**old, "cameras": {**c, "min_clearance_mm": 0.0}}
    r = old.get("render")
    if isinstance(r, dict) and "denoise_prefilter" not in r:  # denoised guides were prefiltered accurately
        r = {**r, "denoise_prefilter": "accurate" if r.get("denoiser", "none") != "none" else "fast"}
        old = {**old, "render": r}
    if isinstance(r, dict) and "twins" not in r:
        r = dict(r)
        if r.get("twin_margin_px") is None:
            r.pop("twin_margin_px", None)
            r["twins"] = "full"
        old = {**old, "render": r}
    return old


def _as_made(recipe: Recipe, out: Path, split: str) -> Recipe:
    """The recipe a resumed render goes on with: one made before `sensor.rgb.auto_exposure` existed
    metered nothing, and resumes so (as docs/render.md says) when the recipe given leaves the field unset."""
    rgb = recipe.sensor.rgb
    rfile = _recipe_file(out, split)
    if rgb.model != "realistic" or "auto_exposure" in rgb.model_fields_set or not rfile.is_file():
        return recipe
    if not any(scene_complete(sd) for sd in (out / split).glob("*")):
        return recipe
    try:
        old = yaml.safe_load(rfile.read_text()) or {}
    except (OSError, yaml.YAMLError):
        return recipe  # _prepare_root reports the file
    old_rgb = (old.get("sensor") or {}).get("rgb") if isinstance(old, dict) else None
    if not (isinstance(old_rgb, dict) and old_rgb.get("model") == "realistic" and "auto_exposure" not in old_rgb):
        return recipe
    log.info("%s: rendered before sensor.rgb.auto_exposure existed; resuming as it was made (auto_exposure: "
             "false, no metering)", rfile)
    return recipe.model_copy(update={"sensor": recipe.sensor.model_copy(
        update={"rgb": rgb.model_copy(update={"auto_exposure": False})})})


def json_roundtrip(obj):
    return json.loads(dumps_json(obj))


class SceneRenderer:
    """Renders one scene's views (three twins each) into a folder."""

    def __init__(self, recipe: Recipe, library: ObjectLibrary, intr: Intrinsics, threads: int = 0, device=None):
        from .blender import BlenderScene  # bpy only when rendering
        self.recipe, self.library, self.intr, self.device = recipe, library, intr, device
        self.bs = BlenderScene(library, intr, threads or recipe.render.threads, device)

    def render(self, scene_id: int, split: str, seed: int, folder: Path) -> dict:
        from .blender import MARKER_BASE
        R = self.recipe
        t = {"build": 0.0, "physics": 0.0, "camera_sampling": 0.0, "labels": 0.0, "markers": 0.0,
             "render_rgb": 0.0, "render_rgb_marker": 0.0, "render_rgb_markeraug": 0.0, "twin_regions": 0.0,
             "render_rgb_right": 0.0, "denoise": 0.0, "camera_model": 0.0, "write": 0.0}
        t0 = time.perf_counter()
        desc = sample_scene(R, self.library, scene_id, split, seed)
        rngs = scene_rngs(seed, split, scene_id)
        with quiet_stdout():
            self.bs.build(desc)
        self.bs.sc.render.use_persistent_data = R.render.persistent_data  # across this scene's renders
        t["build"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        with quiet_stdout():
            physics = self.bs.simulate(desc, R.physics)
        t["physics"] = time.perf_counter() - t0
        if not physics["settled"]:
            log.warning("scene %d: objects still moving after physics.max_time_s=%.1f s (speed %.1f mm/s); "
                        "labels use the final state", scene_id, R.physics.max_time_s,
                        physics["final_linear_speed_mm_s"])
        targets = desc.targets
        if not targets:
            raise DatagenError(f"scene {scene_id}: every target left the room during physics; "
                               f"check physics.drop_region_mm and room.size_mm")
        K = self.intr.K
        W, H = self.intr.width, self.intr.height
        models = {o.name: self.library.get(o.obj_id) for o in targets}
        T_world = {o.name: np.array(o.pose) for o in desc.objects if o.in_room}
        meshes = {o.name: o.mesh(self.library).trimesh() for o in desc.objects if o.in_room}
        obstacles_all = {n: Obstacle.from_mesh(meshes[n], T_world[n]) for n in meshes}
        hulls = list(obstacles_all.values())

        mrng, crng = rngs["markers"], rngs["cameras"]
        Mcfg = R.markers

        def marker_materials(n):
            return [{"grey": uniform(mrng, Mcfg.material.grey), "roughness": uniform(mrng, Mcfg.material.roughness),
                     "specular": uniform(mrng, Mcfg.material.specular)} for _ in range(n)]

        fixed = []
        if Mcfg.fixed:
            for o in targets:
                m = models[o.name]
                fixed += [{"host": o.name, "center_model": c.tolist(), "radius": m.marker_radius}
                          for c in m.marker_centers]
        self.bs.set_markers("marker", fixed, marker_materials(len(fixed)), Mcfg.indirect,
                            Mcfg.bounce_shadows)

        dirs = ["rgb", "rgb_marker", "rgb_markeraug", "depth", "depth_marker", "depth_markeraug", "mask",
                "mask_visib", "mask_marker", "mask_markeraug", "mask_marker_id", "mask_markeraug_id"]
        sensing = R.sensor.depth != "exact"
        if sensing:  # the depth sensor's view of each twin, beside the exact depths
            dirs += ["depth_sensor", "depth_sensor_marker", "depth_sensor_markeraug"]
        if R.sensor.depth == "stereo":  # the pair's right images of the three twins
            dirs += ["rgb_right", "rgb_right_marker", "rgb_right_markeraug"]
        srng, camrng = rngs["sensor"], rngs["camera"]
        realistic = R.sensor.rgb.model == "realistic"
        scene_sensor = {}
        for d in dirs:
            (folder / d).mkdir(parents=True, exist_ok=True)
        scene_gt, scene_camera, scene_info, scene_markers, cams, twin_boxes = {}, {}, {}, {}, [], {}
        ext = R.output.rgb_format
        C = R.cameras
        for im_id in range(C.views_per_scene):
            view_seed = cycles_view_seed(desc.cycles_seed, im_id)
            sensor_seed = int(srng.integers(0, 2**63 - 1))  # one per view, the same for its three twins
            cdraw = draw_camera(camrng, R.sensor.rgb) if realistic else None  # likewise shared
            # ---- camera: sample until the looked-at target is visible enough
            t0 = time.perf_counter()
            lab_time = 0.0
            accepted, too_close = None, 0
            for attempt in range(C.max_tries):
                look = targets[int(crng.integers(len(targets)))]
                Twc = sample_camera(crng, C, T_world[look.name][:3, 3])
                if C.min_clearance_mm > 0 and not sphere_is_free(Twc[:3, 3], 0.0, C.min_clearance_mm, hulls, -np.inf):
                    too_close += 1  # the lens inside or against an object
                    continue
                Tcw = invert_pose(Twc)
                pc = Tcw[:3, :3] @ T_world[look.name][:3, 3] + Tcw[:3, 3]
                if pc[2] <= 0:
                    continue
                u, v = (K @ pc)[:2] / pc[2]
                if not (0 <= u < W and 0 <= v < H):
                    continue
                self.bs.set_camera(Twc)
                self.bs.show_markers(None)
                with quiet_stdout():
                    depth, index, dt = self.bs.render_labels(view_seed)
                lab_time += dt
                poses_c = {o.name: Tcw @ T_world[o.name] for o in targets}
                boxes, crossing = {}, set()  # crossing: models through the camera plane (unbounded projection)
                for o in targets:
                    Tc = poses_c[o.name]
                    vc = meshes[o.name].vertices @ Tc[:3, :3].T + Tc[:3, 3]
                    if (vc[:, 2] <= 1.0).all():
                        continue
                    if (vc[:, 2] <= 1.0).any():
                        crossing.add(o.name)
                    boxes[o.name] = [0, 0, W, H] if o.name in crossing else \
                        bbox_projected(K, Tc[:3, :3], Tc[:3, 3], meshes[o.name].vertices)
                with quiet_stdout():
                    sil, dt = self.bs.render_silhouettes(group_non_overlapping(boxes), view_seed)
                lab_time += dt
                full = sil.get(look.name)
                visib = index == self.bs.pass_index[look.name]
                frac = visib.sum() / full.sum() if full is not None and full.sum() > 0 else 0.0
                if frac >= C.min_visib_fract and visib.sum() > 0:
                    accepted = (Twc, Tcw, depth, index, sil, poses_c, boxes, crossing, float(pc[2]))
                    break
            t["labels"] += lab_time
            t["camera_sampling"] += time.perf_counter() - t0 - lab_time
            if accepted is None:
                raise DatagenError(
                    f"scene {scene_id} view {im_id}: no camera met the constraints in cameras.max_tries="
                    f"{C.max_tries} tries (cameras.min_visib_fract={C.min_visib_fract}, cameras.distance_mm="
                    f"{list(C.distance_mm)}, cameras.elevation_deg={list(C.elevation_deg)}; {too_close} of the tries "
                    f"had an object within cameras.min_clearance_mm={C.min_clearance_mm:g} of the lens); relax them")
            Twc, Tcw, depth, index, sil, poses_c, boxes, crossing, focus_mm = accepted
            pad = PAD_PX
            if cdraw is not None:
                scene_sensor[str(im_id)] = {**cdraw.record(), "focus_mm": focus_mm if cdraw.fstop else None}
                if cdraw.fstop is not None:  # defocus carries a marker's change up to a blur radius away
                    self.bs.set_focus(focus_mm, cdraw.fstop)
                    f = max(K[0, 0], K[1, 1])  # the blur's reach along the finer pixel axis
                    pad += int(np.ceil(coc_px(depth, focus_mm, cdraw.fstop, self.bs.lens_mm, f) / 2)) + 1

            # ---- random markers for this view
            t0 = time.perf_counter()
            aug, placed = [], []
            for o in targets:
                want = int(mrng.integers(Mcfg.random_count[0], Mcfg.random_count[1] + 1))
                others = [ob for n, ob in obstacles_all.items() if n != o.name]
                cs = sample_markers_on_host(meshes[o.name], T_world[o.name], want, Mcfg.radius_mm, Mcfg.min_gap_mm,
                                            others, placed, mrng, Mcfg.max_tries)
                if len(cs) < want:
                    log.warning("scene %d view %d: placed %d of %d random markers on %s (markers.max_tries=%d)",
                                scene_id, im_id, len(cs), want, o.name, Mcfg.max_tries)
                aug += [{"host": o.name, "center_model": c.tolist(), "radius": Mcfg.radius_mm} for c in cs]
            self.bs.set_markers("markeraug", aug, marker_materials(len(aug)), Mcfg.indirect,
                                Mcfg.bounce_shadows)
            t["markers"] += time.perf_counter() - t0

            # ---- the three twins: same scene, camera, lights and Cycles seed
            name = f"{im_id:06d}.{ext}"
            rc = R.render
            self.bs.show_markers(None)
            passes = rc.denoiser == "oidn"  # denoised after compositing: twins agree with full ones
            layered = passes or realistic  # float images, composited before denoising and the camera model

            def beauty(border):
                if layered:
                    return self.bs.render_passes(rc, view_seed, border, guides=passes)
                return self.bs.render_beauty(rc, view_seed, border)

            def finish(img, draw):
                """The written 8-bit image of a composited twin: denoised, then the camera model."""
                if passes:
                    img, dt_d = self.bs.denoise(img, linear=realistic, prefilter=rc.denoise_prefilter)
                    t["denoise"] += dt_d
                elif realistic:
                    img = img["rgb"]
                if not realistic:
                    return img
                t0 = time.perf_counter()
                out, _ = self.bs.tone_map(expose(img, draw))
                out = compress(out, draw)
                t["camera_model"] += time.perf_counter() - t0
                return out

            with quiet_stdout():
                plain_p, dt = beauty(None)
                t["render_rgb"] += dt
                if cdraw is not None and R.sensor.rgb.auto_white_balance:  # from the markerless twin, for all three
                    awb = grey_world(plain_p["rgb"])
                    cdraw = balanced(cdraw, awb)
                    scene_sensor[str(im_id)].update(awb_gains=list(awb), wb_gains=list(cdraw.wb_gains))
                if cdraw is not None and R.sensor.rgb.auto_exposure:  # metered likewise, after the balance
                    ev = metered_ev(plain_p["rgb"], cdraw.wb_gains, R.sensor.rgb.exposure_target)
                    cdraw = metered(cdraw, ev)
                    scene_sensor[str(im_id)].update(metered_ev=ev, exposure_ev=cdraw.exposure_ev)
                plain = finish(plain_p, cdraw)
            write_image_atomic(folder / "rgb" / name, plain, R.output.jpg_quality)
            variant_passes, variant_rgb = {}, {}
            lights = camera_lights(desc.lights(), Tcw) if rc.twins == "influence" else []
            for variant, spec in (("marker", fixed), ("markeraug", aug)):
                self.bs.show_markers(variant)
                with quiet_stdout():
                    d_v, i_v, dt = self.bs.render_labels(view_seed)
                t["labels"] += dt
                centers = [poses_c[m["host"]][:3, :3] @ np.asarray(m["center_model"], float) +
                           poses_c[m["host"]][:3, 3] for m in spec]  # camera frame, mm
                if rc.twins == "influence":  # only where these markers can change the image
                    t0 = time.perf_counter()
                    region = influence_region(depth, K, np.reshape(centers, (-1, 3)), [m["radius"] for m in spec],
                                              lights, i_v >= MARKER_BASE, pad=pad)
                    borders = region_boxes(region)
                    t["twin_regions"] += time.perf_counter() - t0
                else:
                    borders = [(0, 0, W, H)]
                img = {k: a.copy() for k, a in plain_p.items()} if layered else plain_p.copy()
                dt = 0.0
                for box in borders:
                    x0, y0, x1, y1 = box
                    border = None if box == (0, 0, W, H) else box
                    with quiet_stdout():
                        part, dt_box = beauty(border)
                    if layered:
                        for k in img:
                            img[k][y0:y1, x0:x1] = part[k][y0:y1, x0:x1]
                    else:
                        img[y0:y1, x0:x1] = part[y0:y1, x0:x1]
                    dt += dt_box
                t[f"render_rgb_{variant}"] += dt
                with quiet_stdout():
                    img = finish(img, cdraw)
                write_image_atomic(folder / f"rgb_{variant}" / name, img, R.output.jpg_quality)
                variant_rgb[variant] = img
                twin_boxes.setdefault(str(im_id), {})[variant] = [list(b) for b in borders]
                variant_passes[variant] = (d_v, i_v, spec, centers)
            right = {}
            if R.sensor.depth == "stereo":  # the pair's right camera sees every twin too, with its own noise
                self.bs.set_camera(Twc @ make_pose(np.eye(3), [R.sensor.stereo_baseline_mm, 0.0, 0.0]))
                rdraw = replace(cdraw, noise_seed=(cdraw.noise_seed + 1) % 2**63) if cdraw is not None else None
                try:
                    for sub, variant in (("", None), ("_marker", "marker"), ("_markeraug", "markeraug")):
                        self.bs.show_markers(variant)
                        with quiet_stdout():
                            img, dt = beauty(None)
                            t["render_rgb_right"] += dt
                            right[sub] = finish(img, rdraw)
                        t0 = time.perf_counter()
                        write_image_atomic(folder / f"rgb_right{sub}" / name, right[sub], R.output.jpg_quality)
                        t["write"] += time.perf_counter() - t0
                finally:
                    self.bs.show_markers(None)
                    self.bs.set_camera(Twc)
            self.bs.set_focus(None)
            self.bs.show_markers(None)

            # ---- labels
            t0 = time.perf_counter()
            gts, infos = [], []
            gt_index = {o.name: k for k, o in enumerate(targets)}
            for gt_id, o in enumerate(targets):
                Tc = poses_c[o.name]
                gts.append({"cam_R_m2c": Tc[:3, :3].ravel().tolist(), "cam_t_m2c": Tc[:3, 3].tolist(),
                            "obj_id": int(o.obj_id)})
                full = sil.get(o.name, np.zeros((H, W), bool))
                vis = index == self.bs.pass_index[o.name]
                bb = boxes.get(o.name)  # the silhouette beyond the image, as the toolkit counts it
                outside = (np.zeros(0, int), np.zeros(0, int))
                if bb is not None and (o.name in crossing or bb[0] < 0 or bb[1] < 0 or bb[0] + bb[2] > W or bb[1] + bb[3] > H):
                    hits = cast_object(meshes[o.name], K, Tc[:3, :3], Tc[:3, 3], (H, W), amodal_canvas(W, H),
                                       outside_only=True)
                    outside = (hits.xs, hits.ys)
                infos.append(gt_info(full, vis, depth, outside))
                write_image_atomic(folder / "mask" / f"{im_id:06d}_{gt_id:06d}.png", full.astype(np.uint8) * 255)
                write_image_atomic(folder / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png",
                                   vis.astype(np.uint8) * 255)
            ds = R.output.depth_scale
            write_image_atomic(folder / "depth" / f"{im_id:06d}.png", depth_to_png(depth, ds))
            if sensing:
                for sub, d_exact, rgb in [("", depth, plain)] + [(f"_{v}", variant_passes[v][0], variant_rgb[v])
                                                                  for v in variant_passes]:
                    noisy = sensor_depth(R.sensor.depth, d_exact, rgb, K, sensor_seed, R.sensor, right.get(sub))
                    write_image_atomic(folder / f"depth_sensor{sub}" / f"{im_id:06d}.png", depth_to_png(noisy, ds))
            markers_json = {}
            for variant, (d_v, i_v, spec, centers) in variant_passes.items():
                write_image_atomic(folder / f"depth_{variant}" / f"{im_id:06d}.png", depth_to_png(d_v, ds))
                write_image_atomic(folder / f"mask_{variant}" / f"{im_id:06d}.png",
                                   (i_v >= MARKER_BASE).astype(np.uint8) * 255)
                # which marker each pixel shows: 0 none, marker_id + 1 (uint16)
                ids = np.where(i_v >= MARKER_BASE, i_v - MARKER_BASE + 1, 0).astype(np.uint16)
                write_image_atomic(folder / f"mask_{variant}_id" / f"{im_id:06d}.png", ids)
                lst = []
                for mid, m in enumerate(spec):
                    px = int((i_v == MARKER_BASE + mid).sum())
                    lst.append({"marker_id": mid, "gt_id": gt_index[m["host"]],
                                "obj_id": int(models[m["host"]].obj_id),
                                "center_model": np.asarray(m["center_model"], float).tolist(),
                                "center_cam": centers[mid].tolist(), "radius": float(m["radius"]),
                                "visible": px > 0, "px_count": px})
                markers_json[variant] = lst
            scene_gt[str(im_id)] = gts
            scene_info[str(im_id)] = infos
            scene_markers[str(im_id)] = markers_json
            scene_camera[str(im_id)] = {"cam_K": K.ravel().tolist(), "depth_scale": ds,
                                        "cam_R_w2c": Tcw[:3, :3].ravel().tolist(), "cam_t_w2c": Tcw[:3, 3].tolist()}
            cams.append(Twc.tolist())
            t["write"] += time.perf_counter() - t0
        t0 = time.perf_counter()
        write_json_atomic(folder / "scene_gt.json", scene_gt)
        write_json_atomic(folder / "scene_gt_info.json", scene_info)
        write_json_atomic(folder / "scene_camera.json", scene_camera)
        write_json_atomic(folder / "scene_markers.json", scene_markers)
        # the render borders each twin was rendered in (x0, y0, x1, y1), composited onto rgb/
        write_json_atomic(folder / "scene_twins.json", {"mode": R.render.twins, "boxes": twin_boxes})
        if realistic:  # each view's colour-camera draw (sensor.rgb), shared by its three twins
            write_json_atomic(folder / "scene_sensor.json", scene_sensor)
        world = desc.to_json()
        world["physics"] = physics
        world["cameras_world"] = cams
        write_json_atomic(folder / "scene_world.json", world)
        t["write"] += time.perf_counter() - t0
        t["views"] = C.views_per_scene
        t["device"] = self.device.record() if self.device is not None else {"type": "CPU", "names": []}
        write_json_atomic(folder / "scene_timings.json", t)
        return t


_WORKER: dict = {}


def _render_job(job: dict) -> dict:
    """Render one scene into its folder (temporary folder, then rename). Runs in any process."""
    key = job["key"]
    r = _WORKER.get(key)
    if r is None:
        recipe = Recipe.model_validate_json(job["recipe"])
        _WORKER.clear()
        r = _WORKER[key] = SceneRenderer(recipe, ObjectLibrary(recipe.objects.models_dir), Intrinsics(*job["intr"]),
                                         job["threads"], _worker_device(job["device"], job["gpus"]))
    split_dir, s = Path(job["split_dir"]), job["scene_id"]
    final = split_dir / f"{s:06d}"
    if scene_complete(final):  # a retried task whose first try finished
        return {"scene_id": s, "timings": read_json(final / "scene_timings.json"), "pid": os.getpid()}
    tmp = split_dir / f".tmp_{s:06d}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        with interrupt.temporary(tmp):
            timings = r.render(s, job["split"], job["seed"], tmp)
            write_content_record(tmp, "render")  # what `datagen validate` compares: edits in place show
            # an incomplete folder left by an older version or a manual copy is replaced
            replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    with open("/proc/self/statm") as f:  # resident set now, after the scene
        rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    return {"scene_id": s, "timings": timings, "pid": os.getpid(), "rss_mb": rss,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


_SLOT: list = [None]  # this worker's number in a local pool: which GPU it takes


def _worker_device(kind: str, gpus: list[int] | None):
    """The device of this process: in a local pool one GPU per worker (worker k takes the k-th, modulo),
    under Ray the GPUs Ray gave the task (it sets CUDA_VISIBLE_DEVICES), otherwise all of them."""
    from .devices import Device, choose
    dev = choose(kind, gpus)
    if _SLOT[0] is not None and dev.type != "CPU" and len(dev.ids) > 1:
        k = _SLOT[0] % len(dev.ids)
        dev = Device(dev.type, [dev.names[k]], [dev.ids[k]])
    return dev


def _worker_init(sys_path: list[str], counter, parent: int) -> None:
    interrupt.worker_init(parent)
    sys.path[:] = sys_path
    if counter is not None:
        with counter.get_lock():
            _SLOT[0] = counter.value
            counter.value += 1


def _run_local_pool(jobs, workers, max_scenes, on_done, retries=3):
    """Scenes in `workers` spawned processes (each its own bpy), each replaced after `max_scenes`.

    Jobs are taken from the iterable as workers free up (2 per worker in flight), so memory stays flat
    however many scenes the split has. A worker that dies (killed, out of memory) breaks the pool; the
    scenes in flight are submitted again to a new pool, up to `retries` times.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool
    from .. import SYS_PATH_BEFORE_BPY
    jobs = iter(jobs)
    retry: list[dict] = []  # the unfinished jobs of a pool that broke, submitted first
    tries = 0
    ctx = interrupt.spawn_context()
    counter = ctx.Value("i", 0)
    init = (SYS_PATH_BEFORE_BPY, counter, os.getpid())
    while True:
        broken = False
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, max_tasks_per_child=max_scenes,
                                 initializer=_worker_init, initargs=init) as pool:
            inflight: dict = {}

            def fill():
                while not broken and len(inflight) < 2 * workers:
                    j = retry.pop() if retry else next(jobs, None)
                    if j is None:
                        return
                    inflight[pool.submit(_render_job, j)] = j
            fill()
            while inflight:
                finished, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for f in finished:
                    j = inflight.pop(f)
                    try:
                        res = f.result()
                    except BrokenProcessPool:
                        broken = True
                        retry.append(j)
                        continue
                    on_done(res)
                fill()
        if not broken:
            return
        interrupt.halt_if_exiting()  # killed by Ctrl-C: no retry
        tries += 1
        if tries > retries:
            raise DatagenError(f"render workers kept dying; scenes {sorted(j['scene_id'] for j in retry)} (and any "
                               f"not started) not rendered after {retries} retries (out of memory? try fewer "
                               f"--workers)")
        log.warning("a render worker died; retrying %d unfinished scene(s) (attempt %d of %d)", len(retry),
                    tries, retries)


def _run_ray(jobs, address, max_scenes, on_done, retries=3):
    try:
        import ray
    except ImportError:
        raise DatagenError("--executor ray needs Ray: pip install 'ray[default]' (an optional extra: "
                           "pip install -e '.[ray]')") from None
    ray.init(address=address, ignore_reinit_error=True, log_to_driver=False,
             **({} if address else {"include_dashboard": False}))
    jobs = iter(jobs)
    first = next(jobs, None)
    if first is None:
        return
    gpu = first["device"] != "cpu"
    task = ray.remote(max_retries=retries, max_calls=max_scenes or 0, num_gpus=1 if gpu else 0)(_render_job)
    # tasks in flight: twice what the cluster runs at once, so memory stays flat however many scenes
    window = 2 * max(1, int(ray.cluster_resources().get("GPU" if gpu else "CPU", 1)))
    pending = itertools.chain([first], jobs)
    refs: list = []

    def fill():
        for j in itertools.islice(pending, max(0, window - len(refs))):
            refs.append(task.remote(dict(j, gpus=None)))  # Ray picks each task's GPU (CUDA_VISIBLE_DEVICES)
    with interrupt.on_interrupt(lambda: [ray.cancel(r, force=True) for r in refs]):
        fill()
        while refs:
            done, refs[:] = ray.wait(refs, num_returns=1)
            for d in done:
                on_done(ray.get(d))
            fill()


def _dispatch(jobs, executor, workers, max_scenes, address, on_done) -> None:
    """Ctrl-C stops the render and its workers at once and removes the scenes they had in progress
    (under this run's lock every `.tmp_*` is this run's; Ray's cancelled tasks may still write)."""
    split_dirs: set[Path] = set()

    def noted(jobs):  # jobs are streamed: their split folders are noted as they pass
        for j in jobs:
            split_dirs.add(Path(j["split_dir"]))
            yield j

    def remove_temporaries():
        for t in (t for d in split_dirs for t in d.glob(".tmp_*")):
            shutil.rmtree(t, ignore_errors=True)
    with interrupt.hard(), interrupt.on_interrupt(remove_temporaries if executor == "local" else lambda: None):
        _dispatch_now(noted(jobs), executor, workers, max_scenes, address, on_done)


def _dispatch_now(jobs, executor, workers, max_scenes, address, on_done) -> None:
    if executor == "ray":
        _run_ray(jobs, address, max_scenes, on_done)
    elif workers > 1 or max_scenes:
        _run_local_pool(jobs, workers, max_scenes, on_done)
    else:
        try:
            for j in jobs:
                on_done(_render_job(j))
        finally:
            for r in _WORKER.values():
                r.bs.close()
            _WORKER.clear()


RENDER_FLAGS = {"scenes": "--scenes", "cameras.views_per_scene": "--views", "render.seed": "--seed",
                "render.samples": "--samples", "render.device": "--device", "render.twins": "--twins",
                "objects.bop_dataset": "--bop-dataset", "render.denoiser": "--denoiser"}


def render_dataset(recipe_path: str | Path, out: str | Path, *, split: str = "train_pbr", scenes: int | None = None,
                   views: int | None = None, seed: int | None = None, resolution: tuple[int, int] | None = None,
                   samples: int | None = None, threads: int = 0, progress: bool = True, sheet: bool = True,
                   workers: int = 1, max_scenes_per_worker: int | None = None, executor: str = "local",
                   address: str | None = None, shard: tuple[int, int] | None = None,
                   overrides: dict | None = None, device: str | None = None,
                   gpus: list[int] | None = None, twins: str | None = None,
                   bop_dataset: str | Path | None = None, denoiser: str | None = None) -> dict:
    """Render (or resume) a dataset; returns a summary with per-stage seconds per view. `bop_dataset`: a
    BOP dataset whose objects (all of them targets, none of the recipe's) and camera replace the recipe's.

    Scenes are independent (seeded by recipe seed, split and scene id), so one worker, K workers,
    a Ray cluster or N shards of a job array all produce the same dataset.
    """
    if split not in SPLITS:
        raise DatagenError(f"unknown split '{split}'; choose from {list(SPLITS)}")
    if workers < 1:
        raise DatagenError(f"--workers must be >= 1, got {workers}")
    if executor not in ("local", "ray"):
        raise DatagenError(f"--executor must be local or ray, got '{executor}'")
    if shard is not None and not (0 <= shard[0] < shard[1]):
        raise DatagenError(f"--shard I/N needs 0 <= I < N, got {shard[0]}/{shard[1]}")
    if threads < 0:
        raise DatagenError(f"--threads must be >= 0 (0: all cores), got {threads}")
    if max_scenes_per_worker is not None and max_scenes_per_worker < 1:
        raise DatagenError(f"--max-scenes-per-worker must be >= 1, got {max_scenes_per_worker}")
    out = check_out(out, "--out")
    overrides = dict(overrides or {})
    if scenes is not None:
        overrides["scenes"] = scenes
    if views is not None:
        overrides["cameras.views_per_scene"] = views
    if seed is not None:
        overrides["render.seed"] = seed
    if samples is not None:
        overrides["render.samples"] = samples
    if device is not None:
        overrides["render.device"] = device
    if twins is not None:
        overrides["render.twins"] = twins
    if denoiser is not None:
        overrides["render.denoiser"] = denoiser
    if bop_dataset is not None:  # its objects and camera, not the recipe's (library distractors name the recipe's library)
        overrides.update({"objects.bop_dataset": str(Path(bop_dataset).resolve()), "objects.models_dir": None,
                          "objects.targets": [], "objects.distractors.library": [], "render.intrinsics": None,
                          "render.camera_json": None})
    recipe = _as_made(load_recipe(recipe_path, overrides, RENDER_FLAGS), out, split)
    M = recipe.markers  # what reaches beyond the influence region, if markers are seen by more rays
    leak = (("markers.indirect", "the markers' bounced light and reflections reach") if M.indirect else
            ("markers.bounce_shadows", "light bounced off the markers' shadows reaches") if M.bounce_shadows else None)
    if leak and recipe.render.twins == "influence":
        log.warning("%s: true with render.twins: influence: %s beyond their influence region, so these twins "
                    "differ from full twins at single pixels (docs/render.md, twins); use --twins full for exact "
                    "twins", *leak)
    intr = resolve_intrinsics(recipe, resolution)
    if resolution is not None:  # validated like the recipe itself, before anything is written
        body = recipe.model_dump(mode="json")
        body["render"]["resolution"] = list(resolution)
        try:
            recipe = Recipe.model_validate(body)
        except ValidationError as e:
            raise DatagenError(format_errors(f"{recipe_path} with --resolution", e)) from None
    library = ObjectLibrary(recipe.objects.models_dir)
    target_ids = [library.resolve(t.object) for t in recipe.objects.targets]
    for oid in target_ids + [library.resolve(x) for x in recipe.objects.distractors.library]:
        library.get(oid).mesh  # fail early on a missing or broken model file
    _check_distractor_models(recipe, recipe_path)
    _check_appearance(recipe)
    _check_stereo(recipe, intr)
    from .devices import choose  # bpy: the device is checked before anything is written
    dev = choose(recipe.render.device, gpus)
    if recipe.render.denoiser == "optix" and dev.type != "OPTIX":
        raise DatagenError(f"{recipe_path}: render.denoiser: optix needs an OptiX device, and this run renders on "
                           f"{dev.type} ({', '.join(dev.names) or 'CPU'}); use render.denoiser: oidn (any device) "
                           f"or none, or --device optix where there is one")
    with output_lock(out):  # one writer per dataset; workers and Ray tasks run under this lock
        return _render_locked(recipe, out, split, intr, library, target_ids, shard, threads, progress, sheet,
                              workers, max_scenes_per_worker, executor, address, dev, gpus)


def _check_distractor_models(recipe: Recipe, recipe_path) -> None:
    """Every model of objects.distractors.models_dir reads, before anything is written."""
    from ..scene import distractor_library
    where = recipe.objects.distractors.models_dir
    if where is None:
        return
    fix = ("objects.distractors.models_dir must be a BOP models folder (obj_XXXXXX.ply + models_info.json), "
           "e.g. another BOP dataset's models/")
    if not where.is_dir():
        raise DatagenError(f"{recipe_path}: objects.distractors.models_dir {where}: folder not found; {fix}")
    if not (where / "models_info.json").is_file():
        raise DatagenError(f"{where / 'models_info.json'}: not found; {fix}")
    lib = distractor_library(str(where))
    if not lib.info:
        raise DatagenError(f"{where / 'models_info.json'}: lists no objects; {fix}")
    for oid in sorted(lib.info):
        lib.get(oid).mesh


def _check_stereo(recipe: Recipe, intr: Intrinsics) -> None:
    """A stereo sensor whose disparity search cannot reach the near end of its range would give wrong
    depths (false matches), not holes, for nearer surfaces: refuse it before rendering."""
    from ..sensors import stereo_disparities
    S = recipe.sensor
    if S.depth != "stereo":
        return
    need = intr.fx * S.stereo_baseline_mm / S.range_mm[0]
    n = stereo_disparities(intr.fx, S.stereo_baseline_mm, S.range_mm[0], intr.width)
    if need > n:
        raise DatagenError(
            f"sensor.depth stereo: a surface at sensor.range_mm's near end ({S.range_mm[0]:g} mm) has a disparity "
            f"of {need:.0f} px, beyond the {n} px the matcher can search at {intr.width} px wide (at most half the "
            f"width); raise sensor.range_mm's near end to {intr.fx * S.stereo_baseline_mm / n:.0f} mm or more, "
            f"shorten sensor.stereo_baseline_mm, or render wider")


def _check_appearance(recipe: Recipe) -> None:
    """Every texture map and HDRI the recipe may draw, decoded once before anything is written: a bad
    one fails here naming its file, not in the middle of a render."""
    from .. import appearance
    appearance.room_textures(recipe.room.texture_dir)
    L = recipe.lights
    if L.hdri_prob is None and recipe.room.style == "realistic" or (L.hdri_prob or 0) > 0:
        for f in appearance.hdri_files(L.hdri_dir):
            appearance.hdri_stats(f)


def _render_locked(recipe, out, split, intr, library, target_ids, shard, threads, progress, sheet, workers,
                   max_scenes_per_worker, executor, address, dev, gpus) -> dict:
    _prepare_root(out, recipe, split, intr, library, target_ids)
    split_dir = out / split
    split_dir.mkdir(parents=True, exist_ok=True)
    clean_stale(out, (".*.tmp", "models/.*.tmp", "models_eval/.*.tmp", f"{split}/.tmp_*", f"{split}/.*.old_*"))
    # a range and a generator, not lists: memory stays flat however many scenes the recipe asks for
    mine = range(recipe.scenes) if shard is None else range(shard[0], recipe.scenes, shard[1])
    finished = {int(d.name) for d in os.scandir(split_dir) if d.name.isdigit() and d.is_dir()}  # one listing,
    finished = {s for s in finished if s in mine and scene_complete(split_dir / f"{s:06d}")}  # not a stat per id
    rj = recipe.model_dump_json()
    base = {"key": recipe.hash() + str(intr), "recipe": rj, "intr": [intr.fx, intr.fy, intr.cx, intr.cy, intr.width,
                                                                      intr.height],
            "threads": threads, "split": split, "seed": recipe.render.seed, "split_dir": str(split_dir),
            "device": dev.type.lower(), "gpus": gpus}
    jobs = (dict(base, scene_id=s) for s in mine if s not in finished)
    from tqdm import tqdm
    bar = tqdm(total=len(mine), initial=len(finished), desc=f"render {split}", unit="scene",
               disable=not progress, file=sys.stderr, dynamic_ncols=True)
    done: list[dict] = []

    def on_done(res):
        done.append(res)
        bar.update(1)

    try:
        try:
            _dispatch(jobs, executor, workers, max_scenes_per_worker, address, on_done)
        except OSError as e:  # a full disk, a file made unwritable under us
            raise DatagenError(f"{e.filename or out}: {e.strerror} while rendering; the {len(done)} scene(s) "
                               f"finished in this run and all earlier ones are complete and intact; fix it "
                               f"(free space, permissions) and rerun the same command to resume") from None
    finally:
        bar.close()
    complete = all(scene_complete(split_dir / f"{s:06d}") for s in range(recipe.scenes))
    if split.startswith("test") and complete:
        write_json_atomic(targets_file(out, split), test_targets(split_dir), indent=None)
    summary = {"out": str(out), "split": split, "scenes": recipe.scenes, "rendered": len(done), "device": dev.record(),
               "workers": {str(r["pid"]): sum(1 for x in done if x["pid"] == r["pid"]) for r in done}}
    timings = [r["timings"] for r in sorted(done, key=lambda r: r["scene_id"])]
    if timings:
        n_views = sum(t["views"] for t in timings)
        keys = [k for k in timings[0] if k not in ("views", "device")]
        summary["seconds_per_view"] = {k: sum(t[k] for t in timings) / n_views for k in keys}
        summary["seconds_per_view"]["total"] = sum(summary["seconds_per_view"].values())
    summary["rss_mb_per_scene"] = [r.get("rss_mb") for r in sorted(done, key=lambda r: r["scene_id"])]
    if sheet and complete:
        p = contact_sheet(split_dir, out / f"contact_sheet_{split}.png")
        summary["contact_sheet"] = str(p) if p else None
    return summary
