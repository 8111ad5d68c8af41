"""One scene's views, three twins each (markerless, fixed markers, random markers), rendered with
Blender into a folder: labels, masks, depth, marker ground truth and the camera model."""
from __future__ import annotations

import contextlib
import logging
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from ..errors import DatagenError
from ..fileio import write_image_atomic, write_json_atomic
from ..geometry import Intrinsics, invert_pose, make_pose
from ..labels import amodal_canvas, bbox_projected, depth_to_png, group_non_overlapping, gt_info
from ..markers.influence import PAD_PX, camera_lights, influence_region, region_boxes
from ..markers.placement import Obstacle, sample_markers_on_host, sphere_is_free
from ..objects import ObjectLibrary
from ..raycast import cast_object
from ..recipe import Recipe
from ..scene import cycles_view_seed, sample_camera, sample_scene, scene_rngs, uniform
from ..sensors import balanced, coc_px, compress, draw_camera, expose, grey_world, metered, metered_ev, sensor_depth


log = logging.getLogger("datagen.render")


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
