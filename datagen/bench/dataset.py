"""Speed on a rendered dataset: the render's own per-view timings, masks and marker removal per image
(one process and several), `datagen inpaint` end to end, and the ray-cast labels against Cycles'."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..bop.dataset import BopDataset, open_dataset
from ..bop.reader import camera_K, find_image, list_scenes, read_depth_mm
from ..fileio import read_image, read_json
from ..inpaint.albedo import AlbedoModels, read_albedo, uses_albedo
from ..inpaint.backends import get_backend, is_remover, read_regions
from ..inpaint.passes import run_passes
from ..markers.masks import dilate, project_markers
from ..markers.stage import depth_folder, image_folder
from ..recipe import load_recipe


def bench_render(dataset: Path | BopDataset, split: str = "train_pbr") -> dict:
    """The render's own per-stage timings (scene_timings.json) per view; `dataset` a folder or a handle."""
    data = open_dataset(dataset)
    rows = [read_json(sd / "scene_timings.json") for sd in data.scenes(split) if (sd / "scene_timings.json").is_file()]
    views = sum(r["views"] for r in rows)
    keys = list(dict.fromkeys(k for r in rows for k in r if k not in ("views", "device")))  # scenes from older versions lack some
    per_view = {k: sum(r.get(k, 0.0) for r in rows) / views for k in keys} if rows else {}
    per_view["total"] = sum(per_view.values())
    beauty = sum(v for k, v in per_view.items() if k.startswith("render_rgb"))
    twins = sum(per_view.get(k, 0.0) for k in ("render_rgb", "render_rgb_marker", "render_rgb_markeraug"))
    cycles = beauty + per_view.get("labels", 0.0)  # the label renders (masks, depth) are Cycles renders too
    devices = sorted({f"{r['device']['type']} ({', '.join(r['device']['names']) or 'CPU'})" for r in rows if "device" in r})
    return {"scenes": len(rows), "views": views, "seconds_per_view": per_view, "devices": devices,
            "views_per_second": 1.0 / per_view["total"] if per_view["total"] else None,
            "twin_cost_ratio": twins / per_view["render_rgb"] if per_view.get("render_rgb") else None,
            "cycles_seconds_per_view": cycles,
            "overhead_ratio": per_view["total"] / cycles if cycles else None,
            "overhead_ratio_beauty_only": per_view["total"] / beauty if beauty else None,
            "label_render_share": per_view.get("labels", 0.0) / cycles if cycles else None,
            "image": bench_image_noise(data, split)}


def bench_image_noise(dataset: Path | BopDataset, split: str = "train_pbr", n: int = 50) -> dict | None:
    """How clean the markerless views are, beside what they cost: the wavelet noise sigma (0-255) and the
    spectral step of up to `n` views (image-stats' measures; LM-O's real photographs: sigma 0.7-1.5)."""
    from ..errors import DatagenError
    from ..imstats import image_set, noise_sigma, spectral_step
    data = open_dataset(dataset)
    if not data.scenes(split):
        return None
    try:
        ims = [im for _, im in image_set(str(data.root), n)]
    except DatagenError:  # images too small for the spectrum (the test suite's 80x60 renders)
        return None
    sig, step = [noise_sigma(im) for im in ims], [spectral_step(im) for im in ims]
    return {"views": len(ims), "noise_sigma_median": float(np.median(sig)), "noise_sigma_range": [min(sig), max(sig)],
            "spectral_step_median": float(np.nanmedian(step)), "spectral_step_max": float(np.nanmax(step))}


def bench_masks_inpaint(dataset: Path | BopDataset, split: str = "train_pbr", variant: str = "marker",
                        backend: str = "telea", max_images: int = 40, part: tuple[int, int] = (0, 1),
                        start=None) -> dict:
    """Masks + removal per image, timed apart from reading; the first image is run once untimed before
    (first calls set up kernels and caches). `part` (i, n): only every n-th image from the i-th (one of n
    processes); `start`: a barrier waited on before the first image, so the processes run side by side."""
    fn = get_backend(backend)
    data = open_dataset(dataset)
    models = AlbedoModels(data.root / "models")
    t_mask = t_inp = 0.0
    n = markers = max_markers = seen = 0
    if start is not None:
        start.wait()
    for sd in data.scenes(split):
        cams, smark = data.camera(sd), data.markers(sd)
        gt = data.gt(sd) if (sd / "scene_gt.json").is_file() else {}
        for im_key in sorted(cams, key=int):
            if n >= max_images:
                break
            seen += 1
            if (seen - 1) % part[1] != part[0]:
                continue
            im = int(im_key)
            img = read_image(find_image(sd, image_folder(sd, variant), im))
            K, ds = camera_K(cams, im_key, sd / "scene_camera.json")
            depth = read_depth_mm(find_image(sd, depth_folder(sd, variant), im), ds)
            lst = smark[im_key][variant]
            regions = read_regions(sd, im, len(gt.get(im_key, []))) if is_remover(fn) else None  # read, as the image
            for inst in gt.get(im_key, []) if regions is not None else []:  # models are read once per run, not per image
                models.get(int(inst["obj_id"]))
            for _ in range(2 if n == 0 else 1):  # the last run is timed
                t0 = time.perf_counter()
                m0, _ = project_markers(K, np.array([m["center_cam"] for m in lst]).reshape(-1, 3),
                                        [m["radius"] for m in lst], depth, ds)
                m4, m8 = dilate(m0, 4), dilate(m0, 8)
                t1 = time.perf_counter()
                albedo = (read_albedo(models, gt.get(im_key, []), K, regions, m0, fn.albedo_margin(m0),
                                      where=f"{sd / 'scene_gt.json'}: image {im}")
                          if uses_albedo(getattr(fn, "config", {})) else None)  # None without regions
                run_passes(img, m4, m8, fn, "paper", m0, regions, albedo)
                t2 = time.perf_counter()
            t_mask += t1 - t0
            t_inp += t2 - t1
            n += 1
            markers += len(lst)
            max_markers = max(max_markers, len(lst))
    return {"images": n, "markers_per_image": markers / max(n, 1), "backend": backend,
            "max_markers_per_image": max_markers,
            "masks_ms_per_image": 1000 * t_mask / max(n, 1), "inpaint_ms_per_image": 1000 * t_inp / max(n, 1),
            "images_per_second": n / (t_mask + t_inp) if n else None,
            "resolution": list(img.shape[1::-1]) if n else None}


def _bench_part(q, start, dataset, variant, backend, max_images, i, n) -> None:
    import cv2
    import torch
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    q.put(bench_masks_inpaint(dataset, variant=variant, backend=backend, max_images=max_images, part=(i, n),
                              start=start))


def bench_remover_cores(dataset: Path, variant: str = "marker", backend: str = "learned", max_images: int = 80,
                        processes: int = 2) -> dict:
    """Masks + removal in `processes` concurrent one-thread processes on disjoint images (as
    `datagen inpaint --workers`): images per second together, each timed from a common start."""
    import multiprocessing as mp
    ctx = mp.get_context("spawn")
    q, start = ctx.Queue(), ctx.Barrier(processes)
    ps = [ctx.Process(target=_bench_part, args=(q, start, Path(dataset), variant, backend, max_images // processes,
                                                i, processes)) for i in range(processes)]
    for p in ps:
        p.start()
    parts = [q.get() for _ in ps]
    for p in ps:
        p.join()
    seconds = max((r["masks_ms_per_image"] + r["inpaint_ms_per_image"]) * r["images"] / 1000 for r in parts)
    n = sum(r["images"] for r in parts)
    return {"processes": processes, "images": n, "variant": variant, "backend": backend,
            "markers_per_image": sum(r["markers_per_image"] * r["images"] for r in parts) / max(n, 1),
            "max_markers_per_image": max(r["max_markers_per_image"] for r in parts),
            "images_per_second": n / seconds if seconds else None, "resolution": parts[0]["resolution"]}


def bench_inpaint_command(dataset: Path, out: Path, backend: str = "learned",
                          runs=((1, 1), (2, 1), (None, None)), repeat: int = 5) -> dict:
    """`datagen inpaint` as a user runs it, on a linked view of the dataset (its images and labels shared,
    nothing of it written), its scenes linked `repeat` times under new scene ids so the command's start-up
    (torch, the model) weighs on it as on a dataset of that size: masks first (untimed), then the wall
    time of the call per image, its rate once started, and its split by part (reading, the albedo prior,
    removal, writing) for each (processes, image threads) of `runs` (None: the command's defaults,
    `auto_workers` and `image_threads`). The model's first image, which sets up torch's kernels, is inside
    these figures."""
    import shutil

    from ..inpaint.driver import inpaint_dataset
    from ..links import link_tree
    from ..markers.stage import make_masks
    view = Path(out) / "inpaint_view"
    if view.exists():
        shutil.rmtree(view)
    skip = lambda rel: rel.parts[0] in ("inpaint.json", "masks.json") or any(
        p.startswith(("rgb_inpaint", "mask_marker_proj", "mask_marker_d")) for p in rel.parts)
    link_tree(dataset, view, skip=lambda rel: rel.parts[0] == "train_pbr" or skip(rel))
    src = list_scenes(Path(dataset) / "train_pbr")
    for r in range(repeat):
        for k, sd in enumerate(src):
            link_tree(sd, view / "train_pbr" / f"{r * len(src) + k:06d}", skip=skip)
    make_masks(view, progress=False)
    res = {}
    for w, t in runs:
        t0 = time.perf_counter()
        rec = inpaint_dataset(view, backend=backend, name=f"rgb_bench_w{w}_t{t}", progress=False, workers=w,
                              threads=t)
        wall = time.perf_counter() - t0
        p, th = rec["workers"], rec["threads"]
        key = f"{p} process{'es' if p > 1 else ''} x {th} thread{'s' if th > 1 else ''}"
        res[key + (" (default)" if w is None else "")] = {
            "images": rec["images_made"], "wall_seconds": wall, "images_per_second": rec["images_made"] / wall,
            "images_per_second_once_started": rec["images_made"] / rec["seconds"],
            "start_seconds": wall - rec["seconds"],
            "ms_per_image": {k: 1000 * v for k, v in rec["seconds_per_image"].items()}}
    first = next(iter(sorted(view.glob("train_pbr/*/rgb_marker/*"))), None)
    size = list(read_image(first).shape[1::-1]) if first else None
    shutil.rmtree(view)
    return {"backend": backend, "resolution": size, **res}


def bench_raycast_labels(dataset: Path | BopDataset, split: str = "train_pbr", max_views: int = 6) -> dict:
    """The labels by casting pixel-centre rays at the scene's meshes (Embree through trimesh) against
    the dataset's Cycles label renders: pixels that differ in mask, mask_visib, marker masks and depth,
    and the seconds per view of both (the cast does what the renders do for an accepted view: the
    markerless labels, each target alone, the two twins' labels)."""
    import trimesh

    from ..objects import ObjectLibrary
    from ..procedural import primitive_mesh
    from ..raycast import cast_scene
    from ..scene import distractor_library, scene_lights
    data = open_dataset(dataset)
    dataset = data.root
    recipe = load_recipe(dataset / ("recipe.yaml" if split == "train_pbr" else f"recipe_{split}.yaml"))
    library = ObjectLibrary(recipe.objects.models_dir)
    diff = {"mask": 0, "mask_visib": 0, "mask_marker": 0, "depth": 0}
    pixels = views = 0
    t_cast, t_render = 0.0, []
    for sd in data.scenes(split):
        world, cams = read_json(sd / "scene_world.json"), data.camera(sd)
        marks, timing = data.markers(sd), read_json(sd / "scene_timings.json")
        sx, sy, sz = world["room_size"]
        room = trimesh.creation.box(extents=(sx, sy, sz))  # the inside faces are the room's floor, walls, ceiling
        room.apply_translation((0, 0, sz / 2))
        if world.get("hdri"):  # an open scene under an HDRI: only a wide floor
            from ..scene import OPEN_FLOOR
            room = trimesh.creation.box(extents=(sx * OPEN_FLOOR, sy * OPEN_FLOOR, 1e-3))
        lamps = []
        for panel in (x for x in scene_lights(world) if x["kind"] == "rect"):
            lamp = trimesh.creation.box(extents=(2 * panel["half_size"][0], 2 * panel["half_size"][1], 1e-3))
            lamps.append(lamp.apply_translation(panel["center"]))  # the emitting ceiling panel, seen by camera rays
        objs = [o for o in world["objects"] if o["in_room"]]
        meshes = []
        for o in objs:
            lib = distractor_library(o["models_dir"]) if o.get("models_dir") else library
            md = lib.get(o["obj_id"]).mesh if o["obj_id"] is not None else \
                primitive_mesh(o["primitive"]["kind"], o["primitive"]["dims"])
            m = md.trimesh()
            m.apply_transform(np.asarray(o["pose"], float))
            meshes.append(m)
        targets = [k for k, o in enumerate(objs) if o["role"] == "target"]
        for im_key in sorted(cams, key=int):
            if views >= max_views:
                break
            im = int(im_key)
            K, ds = camera_K(cams, im_key, sd / "scene_camera.json")
            T = np.eye(4)
            T[:3, :3] = np.reshape(cams[im_key]["cam_R_w2c"], (3, 3))
            T[:3, 3] = cams[im_key]["cam_t_w2c"]
            depth_png = read_depth_mm(find_image(sd, "depth", im), ds)
            shape = depth_png.shape
            t0 = time.perf_counter()
            parts = [m.copy().apply_transform(T) for m in meshes] + [room.copy().apply_transform(T)] + \
                [lamp.copy().apply_transform(T) for lamp in lamps]
            depth, index = cast_scene(parts, K, shape)
            full = {k: cast_scene([parts[k]], K, shape)[1] == 0 for k in targets}
            twins = {}
            for v in ("marker", "markeraug"):
                spheres = [trimesh.creation.icosphere(subdivisions=4, radius=m["radius"]).apply_translation(m["center_cam"])
                           for m in marks[im_key][v]]
                twins[v] = cast_scene(parts + spheres, K, shape)[1] >= len(parts)
            t_cast += time.perf_counter() - t0
            for gt_id, k in enumerate(targets):
                diff["mask_visib"] += int(((index == k) != (read_image(sd / "mask_visib" / f"{im:06d}_{gt_id:06d}.png",
                                                                        unchanged=True) > 0)).sum())
                diff["mask"] += int((full[k] != (read_image(sd / "mask" / f"{im:06d}_{gt_id:06d}.png",
                                                            unchanged=True) > 0)).sum())
            for v, m in twins.items():
                diff["mask_marker"] += int((m != (read_image(sd / f"mask_{v}" / f"{im:06d}.png", unchanged=True) > 0)).sum())
            diff["depth"] += int((np.abs(np.round(depth / ds) * ds - depth_png) > ds + 1e-9).sum())
            pixels += shape[0] * shape[1]
            views += 1
            t_render.append(timing["labels"] / timing["views"])
    return {"views": views, "pixels": pixels, "pixels_differing": diff,
            "seconds_per_view_cast": t_cast / max(views, 1),
            "seconds_per_view_cycles_labels": float(np.mean(t_render)) if t_render else None}
