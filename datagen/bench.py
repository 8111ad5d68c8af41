"""`datagen bench`: measured speed of the stages, reported as rates and per-stage breakdowns.

Timing belongs here, not in tests. The render breakdown is read from the dataset's own
scene_timings.json (written while rendering); masks and inpainting are timed here on its images.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from .bop.reader import camera_K, find_image, list_scenes, read_depth_mm
from .fileio import read_image, read_json, write_bytes_atomic, write_json_atomic
from .guard import check_out
from .inpaint.albedo import AlbedoModels, read_albedo, uses_albedo
from .inpaint.backends import get_backend, is_remover, read_regions
from .inpaint.passes import run_passes
from .markers.masks import dilate, project_markers
from .markers.stage import depth_folder, image_folder
from .recipe import load_recipe


def bench_render(dataset: Path, split: str = "train_pbr") -> dict:
    rows = [read_json(sd / "scene_timings.json") for sd in list_scenes(dataset / split)
            if (sd / "scene_timings.json").is_file()]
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
            "image": bench_image_noise(dataset, split)}


def bench_image_noise(dataset: Path, split: str = "train_pbr", n: int = 50) -> dict | None:
    """How clean the markerless views are, beside what they cost: the wavelet noise sigma (0-255) and the
    spectral step of up to `n` views (image-stats' measures; LM-O's real photographs: sigma 0.7-1.5)."""
    from .errors import DatagenError
    from .imstats import image_set, noise_sigma, spectral_step
    if not list_scenes(dataset / split):
        return None
    try:
        ims = [im for _, im in image_set(str(dataset), n)]
    except DatagenError:  # images too small for the spectrum (the test suite's 80x60 renders)
        return None
    sig, step = [noise_sigma(im) for im in ims], [spectral_step(im) for im in ims]
    return {"views": len(ims), "noise_sigma_median": float(np.median(sig)), "noise_sigma_range": [min(sig), max(sig)],
            "spectral_step_median": float(np.nanmedian(step)), "spectral_step_max": float(np.nanmax(step))}


def bench_masks_inpaint(dataset: Path, split: str = "train_pbr", variant: str = "marker",
                        backend: str = "telea", max_images: int = 40, part: tuple[int, int] = (0, 1),
                        start=None) -> dict:
    """Masks + removal per image, timed apart from reading; the first image is run once untimed before
    (first calls set up kernels and caches). `part` (i, n): only every n-th image from the i-th (one of n
    processes); `start`: a barrier waited on before the first image, so the processes run side by side."""
    fn = get_backend(backend)
    models = AlbedoModels(dataset / "models")
    t_mask = t_inp = 0.0
    n = markers = max_markers = seen = 0
    if start is not None:
        start.wait()
    for sd in list_scenes(dataset / split):
        cams = read_json(sd / "scene_camera.json")
        smark = read_json(sd / "scene_markers.json")
        gt = read_json(sd / "scene_gt.json") if (sd / "scene_gt.json").is_file() else {}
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

    from .inpaint.driver import inpaint_dataset
    from .links import link_tree
    from .markers.stage import make_masks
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


def bench_remover_markers(recipe: Path, out: Path, count: int = 10, scenes: int = 2, views: int = 10) -> dict:
    """The default remover at `count` random markers per target (markeraug twin of a render of the recipe
    at 4 samples, which removal does not care about): 1 process and 2 concurrent ones."""
    from .render.runner import render_dataset
    d = out / f"remover_{count}_markers"
    render_dataset(recipe, d, scenes=scenes, views=views, progress=False, sheet=False,
                   overrides={"markers.random_count": [count, count], "render.samples": 4})
    one = bench_masks_inpaint(d, variant="markeraug", backend="learned", max_images=scenes * views)
    return {"markers": count, "one": one, "two": bench_remover_cores(d, "markeraug", max_images=scenes * views)}


def twin_bound(influence: Path, full: Path, split: str = "train_pbr") -> dict:
    """The influence twins against full twins of the same seed: outside the rendered borders the mean
    and 99.99th percentile of |diff| (of 255) and the largest connected blob above 8/255 (a cut-off
    shadow would be one); inside, the largest difference (0: identical). Denoised twins are denoised
    whole after compositing, and the denoiser carries the few outside differences across the borders,
    so inside them the bound is that of the outside (no pixel above 8/255) instead of identity; so does
    a realistic colour camera (`sensor.rgb`: its blur streak and JPEG blocks straddle the borders)."""
    import cv2

    from .markers.influence import boxes_mask
    rec = load_recipe(influence / "recipe.yaml")
    denoised = rec.render.denoiser != "none"
    bound_inside = 8 if denoised or rec.sensor.rgb.model == "realistic" else 0
    out_d, worst_in, blob, n = [], 0, 0, 0
    for sd in list_scenes(influence / split):
        twins = read_json(sd / "scene_twins.json")["boxes"]
        for im_key, per_variant in twins.items():
            for v, boxes in per_variant.items():
                im = int(im_key)
                a = read_image(find_image(sd, f"rgb_{v}", im)).astype(np.int16)
                b = read_image(find_image(full / split / sd.name, f"rgb_{v}", im)).astype(np.int16)
                d = np.abs(a - b).max(-1)
                inside = boxes_mask(boxes, d.shape)
                worst_in = max(worst_in, int(d[inside].max()) if inside.any() else 0)
                out_d.append(d[~inside])
                k, _, st, _ = cv2.connectedComponentsWithStats(((d > 8) & ~inside).astype(np.uint8), connectivity=8)
                blob = max(blob, int(st[1:, 4].max()) if k > 1 else 0)
                n += 1
    o = np.concatenate(out_d) if out_d else np.zeros(0)
    return {"twins": n, "mean_abs_diff_outside": float(o.mean()) if o.size else 0.0,
            "p9999_abs_diff_outside": float(np.percentile(o, 99.99)) if o.size else 0.0,
            "max_abs_diff_outside": int(o.max()) if o.size else 0, "largest_blob_above_8": blob,
            "pixels_above_8_outside": int((o > 8).sum()), "max_abs_diff_inside": worst_in, "denoised": denoised,
            "bound_inside": bound_inside,
            "meets_bound": bool(o.size == 0 or (o.mean() <= 0.1 and np.percentile(o, 99.99) <= 4 and blob <= 4))
            and worst_in <= bound_inside}


def bench_twins(recipe: Path, out: Path, scenes: int = 1, views: int = 3, resolution=None, denoiser: str | None = None
                ) -> dict:
    """`render.twins: full` and `influence` on the same views: seconds per view, twin cost ratio
    (three twins / one render, Cycles time), and the influence twins' bound against the full ones;
    `denoiser` overrides the recipe's (oidn: both denoised after compositing)."""
    from .render.runner import render_dataset
    kw = dict(scenes=scenes, views=views, progress=False, sheet=False, resolution=resolution,
              overrides={"render.denoiser": denoiser} if denoiser else None)
    tag = f"twins_{denoiser}_" if denoiser else "twins_"
    res = {}
    for mode in ("full", "influence"):
        render_dataset(recipe, out / f"{tag}{mode}", twins=mode, **kw)
        r = bench_render(out / f"{tag}{mode}")
        res[mode] = {"twin_cost_ratio": r["twin_cost_ratio"], "seconds_per_view": r["seconds_per_view"]["total"],
                     "stages": r["seconds_per_view"]}
    res["views"] = scenes * views
    res["resolution"] = list(resolution) if resolution else None
    res["denoiser"] = load_recipe(out / f"{tag}influence" / "recipe.yaml").render.denoiser
    res["bound"] = twin_bound(out / f"{tag}influence", out / f"{tag}full")
    return res


STYLES = {"realistic": {"room.style": "realistic"}, "randomised": {"room.style": "randomised"},
          "realistic + camera model": {"room.style": "realistic", "sensor.rgb.model": "realistic"},
          "realistic + stereo": {"room.style": "realistic", "sensor.depth": "stereo"}}


def bench_styles(recipe: Path, out: Path, scenes: int = 1, views: int = 3) -> dict:
    """Seconds per view of the recipe in each room style, and with the colour camera and the stereo
    sensor, on the same scenes and views (at the recipe's own resolution and samples)."""
    from .render.runner import render_dataset
    res = {}
    for name, over in STYLES.items():
        d = out / ("style_" + name.replace(" + ", "_").replace(" ", "_"))
        render_dataset(recipe, d, scenes=scenes, views=views, progress=False, sheet=False, overrides=over)
        r = bench_render(d)
        res[name] = {"seconds_per_view": r["seconds_per_view"]["total"], "twin_cost_ratio": r["twin_cost_ratio"],
                     "stages": r["seconds_per_view"], "views": r["views"]}
    return res


def bench_denoise(recipe: Path, out: Path, resolution=(320, 240), samples=(8, 16, 24, 32), reference: int = 1024) -> dict:
    """Image noise: PSNR of one view (markerless and fixed-marker twin) against a `reference`-sample
    render of the same view, with and without the denoiser (influence twins, denoised after
    compositing), and the beauty and denoise seconds."""
    from skimage.metrics import peak_signal_noise_ratio as psnr

    from .render.runner import render_dataset
    kw = dict(scenes=1, views=1, progress=False, sheet=False, resolution=tuple(resolution))

    def render(name, spp, den):
        d = out / name
        render_dataset(recipe, d, samples=spp, overrides={"render.denoiser": den}, twins="influence", **kw)
        sd = list_scenes(d / "train_pbr")[0]
        return sd, read_json(sd / "scene_timings.json")

    ref_sd, ref_t = render(f"denoise_ref{reference}", reference, "none")
    rows = []
    for spp in samples:
        for den in ("none", "oidn"):
            sd, t = render(f"denoise_{spp}_{den}", spp, den)
            row = {"samples": spp, "denoiser": den, "seconds_render_rgb": t["render_rgb"],
                   "seconds_denoise": t.get("denoise", 0.0) / 3}  # one of the view's three images
            for folder in ("rgb", "rgb_marker"):
                a = read_image(find_image(ref_sd, folder, 0))
                b = read_image(find_image(sd, folder, 0))
                row[f"psnr_{folder}"] = float(psnr(a, b, data_range=255))
            rows.append(row)
    return {"resolution": list(resolution), "reference_samples": reference,
            "reference_seconds": ref_t["render_rgb"], "rows": rows}


def bench_raycast_labels(dataset: Path, split: str = "train_pbr", max_views: int = 6) -> dict:
    """The labels by casting pixel-centre rays at the scene's meshes (Embree through trimesh) against
    the dataset's Cycles label renders: pixels that differ in mask, mask_visib, marker masks and depth,
    and the seconds per view of both (the cast does what the renders do for an accepted view: the
    markerless labels, each target alone, the two twins' labels)."""
    import trimesh

    from .objects import ObjectLibrary
    from .procedural import primitive_mesh
    from .raycast import cast_scene
    from .scene import distractor_library, scene_lights
    recipe = load_recipe(dataset / ("recipe.yaml" if split == "train_pbr" else f"recipe_{split}.yaml"))
    library = ObjectLibrary(recipe.objects.models_dir)
    diff = {"mask": 0, "mask_visib": 0, "mask_marker": 0, "depth": 0}
    pixels = views = 0
    t_cast, t_render = 0.0, []
    for sd in list_scenes(dataset / split):
        world, cams = read_json(sd / "scene_world.json"), read_json(sd / "scene_camera.json")
        marks, timing = read_json(sd / "scene_markers.json"), read_json(sd / "scene_timings.json")
        sx, sy, sz = world["room_size"]
        room = trimesh.creation.box(extents=(sx, sy, sz))  # the inside faces are the room's floor, walls, ceiling
        room.apply_translation((0, 0, sz / 2))
        if world.get("hdri"):  # an open scene under an HDRI: only a wide floor
            from .scene import OPEN_FLOOR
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


def bench_persistent(recipe: Path, out: Path, scenes: int = 1, views: int = 4) -> dict:
    """Cycles persistent data on and off for the same scenes: render time per view, and whether the
    images and labels stay identical."""
    from .render.runner import render_dataset
    kw = dict(scenes=scenes, views=views, progress=False, sheet=False)
    dirs = {flag: out / f"persistent_{'on' if flag else 'off'}" for flag in (False, True)}
    for flag, d in dirs.items():
        render_dataset(recipe, d, overrides={"render.persistent_data": flag}, **kw)
    same = True
    for sd in list_scenes(dirs[False] / "train_pbr"):
        other = dirs[True] / "train_pbr" / sd.name
        for f in sorted(sd.rglob("*")):
            if f.is_file() and f.name not in ("scene_timings.json", ".content.datagen.json"):  # the record hashes the timings
                same &= (other / f.relative_to(sd)).read_bytes() == f.read_bytes()
    off, on = (bench_render(dirs[f]) for f in (False, True))
    t_off, t_on = off["seconds_per_view"]["total"], on["seconds_per_view"]["total"]
    return {"views": scenes * views, "seconds_per_view_off": t_off, "seconds_per_view_on": t_on,
            "cycles_seconds_per_view_off": off["cycles_seconds_per_view"],
            "cycles_seconds_per_view_on": on["cycles_seconds_per_view"],
            "speedup": t_off / t_on, "identical_output": bool(same)}


def bench_memory(recipe: Path, out: Path, scenes: int = 60) -> dict:
    """Resident memory after each scene, all in one worker process (no restarts)."""
    from .render.runner import render_dataset
    s = render_dataset(recipe, out / "memory", scenes=scenes, views=1, progress=False, sheet=False, workers=1,
                       max_scenes_per_worker=10**6)
    rss = s["rss_mb_per_scene"]
    ref = rss[9] if len(rss) > 9 else rss[0]
    return {"scenes": len(rss), "rss_mb_scene10": ref, "rss_mb_max_after_10": max(rss[9:] or rss),
            "growth_from_scene10": max(rss[9:] or rss) / ref - 1, "rss_mb": rss}


def bench_scaling(recipe: Path, out: Path, scenes: int = 4, resolution=(160, 120)) -> dict:
    """Wall time of the same scenes with 1 worker (all threads), 2 workers (1 thread each) and Ray."""
    import shutil
    from .render.runner import render_dataset
    res = {}
    for name, kw in (("1 worker", dict(workers=1)), ("2 workers", dict(workers=2, threads=1)),
                     ("ray", dict(executor="ray", threads=1))):
        d = out / "scaling" / name.replace(" ", "_")
        shutil.rmtree(d, ignore_errors=True)
        t0 = time.perf_counter()
        try:
            render_dataset(recipe, d, scenes=scenes, resolution=resolution, progress=False, sheet=False, **kw)
        except Exception as e:  # Ray is optional
            res[name] = {"error": str(e)}
            continue
        res[name] = {"seconds": time.perf_counter() - t0}
    base = res["1 worker"]["seconds"]
    for v in res.values():
        if "seconds" in v:
            v["speedup"] = base / v["seconds"]
    return res


def run_bench(dataset: Path, out: Path, recipe: Path | None = None, tiny: Path | None = None,
              quick: bool = False) -> dict:
    """Every measurement; `quick` skips the ones that render (twins, memory, scaling)."""
    dataset, out = Path(dataset), check_out(out, "--out")
    root = Path(__file__).resolve().parent.parent / "blender_scenes"
    recipe = recipe or root / "default.yaml"
    tiny = tiny or root / "tiny.yaml"
    from .inpaint.learned import DEFAULT_MODEL
    res = {"dataset": str(dataset), "render": bench_render(dataset), "masks_inpaint": bench_masks_inpaint(dataset),
           "remover": bench_masks_inpaint(dataset, backend="learned") if DEFAULT_MODEL.is_file() else None,
           "remover_two": bench_remover_cores(dataset) if DEFAULT_MODEL.is_file() else None,
           "inpaint_command": bench_inpaint_command(dataset, out) if DEFAULT_MODEL.is_file() else None,
           "raycast_labels": bench_raycast_labels(dataset)}
    if not quick:
        if DEFAULT_MODEL.is_file():
            res["remover_10"] = bench_remover_markers(recipe, out)
        res["styles"] = bench_styles(recipe, out)
        res["twins"] = bench_twins(recipe, out)
        res["twins_denoised"] = bench_twins(recipe, out, views=3, resolution=(320, 240), denoiser="oidn")
        res["denoise"] = bench_denoise(recipe, out)
        res["persistent_data"] = bench_persistent(recipe, out)
        res["memory"] = bench_memory(tiny, out)
        res["scaling"] = bench_scaling(tiny, out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "bench.json", res)
    write_bytes_atomic(out / "bench.md", (markdown(res) + "\n").encode())
    return res


def markdown(res: dict) -> str:
    r, m = res["render"], res["masks_inpaint"]
    lines = ["# datagen bench", "", f"dataset: {res['dataset']} ({r['scenes']} scenes, {r['views']} views), rendered on "
             f"{', '.join(r.get('devices') or ['?'])}: {r['views_per_second'] or 0:.3f} views per second (each view: "
             f"labels and three twins)", "",
             "| stage | seconds per view |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in r["seconds_per_view"].items()]
    im = r.get("image")
    if im:
        lines += ["", f"- image noise of {im['views']} markerless views: wavelet sigma median {im['noise_sigma_median']:.2f} "
                      f"({im['noise_sigma_range'][0]:.2f}-{im['noise_sigma_range'][1]:.2f}; real photographs 0.7-1.5), "
                      f"spectral step median {im['spectral_step_median']:.2f} (max {im['spectral_step_max']:.2f})"]
    lines += ["", f"- three twins / one render (Cycles time): {r['twin_cost_ratio']:.2f}",
              f"- total wall / Cycles render time (overhead ratio): {r['overhead_ratio']:.3f} (the label renders, "
              f"{100 * r['label_render_share']:.0f} % of Cycles time, counted as Cycles; against the beauty renders "
              f"alone {r['overhead_ratio_beauty_only']:.2f})", "",
              f"masks + double-pass {m['backend']} at {m['resolution']}, {m['markers_per_image']:.1f} markers/image: "
              f"{m['masks_ms_per_image']:.1f} ms masks + {m['inpaint_ms_per_image']:.1f} ms inpaint = "
              f"{m['images_per_second']:.1f} images/s"]
    if res.get("remover"):
        m = res["remover"]
        lines += ["", f"masks + learned remover (the default model) at {m['resolution']}, {m['markers_per_image']:.1f} "
                      f"markers/image (at most {m['max_markers_per_image']}): {m['masks_ms_per_image']:.1f} ms masks + "
                      f"{m['inpaint_ms_per_image']:.1f} ms removal = {m['images_per_second']:.1f} images/s"]
    if res.get("remover_two"):
        m = res["remover_two"]
        lines += [f"- in {m['processes']} processes of one thread at once: {m['images_per_second']:.1f} images/s"]
    if res.get("inpaint_command"):
        c = res["inpaint_command"]
        for k, v in c.items():
            if isinstance(v, dict):
                lines.append(f"- `datagen inpaint --backend {c['backend']}` as a user runs it ({k}, {v['images']} images at "
                             f"{c['resolution']}, wall time): {v['images_per_second']:.1f} images/s end to end, "
                             f"{v['images_per_second_once_started']:.1f} once started ({v['start_seconds']:.1f} s "
                             f"start-up); per image and thread "
                             + ", ".join(f"{p} {ms:.1f} ms" for p, ms in v["ms_per_image"].items()))
    if res.get("remover_10"):
        r = res["remover_10"]
        lines += [f"- at {r['markers']} random markers per image (markeraug, {r['one']['images']} images at "
                  f"{r['one']['resolution']}): {r['one']['images_per_second']:.1f} images/s in one process, "
                  f"{r['two']['images_per_second']:.1f} in {r['two']['processes']} at once"]
    if "raycast_labels" in res:
        rl = res["raycast_labels"]
        d = rl["pixels_differing"]
        lines += ["", f"labels by ray casting (Embree) against the Cycles label renders, {rl['views']} views: pixels differing "
                      f"mask {d['mask']}, mask_visib {d['mask_visib']}, marker masks {d['mask_marker']}, depth beyond "
                      f"depth_scale {d['depth']} of {rl['pixels']}; seconds per view {rl['seconds_per_view_cast']:.2f} "
                      f"cast vs {rl['seconds_per_view_cycles_labels']:.2f} Cycles (which includes rejected camera tries)"]
    if "styles" in res:
        lines += ["", "room styles and sensors (the same scenes and views of the recipe):", "",
                  "| recipe | seconds per view | beauty (markerless) | twin cost ratio | right camera | camera model |",
                  "|---|---|---|---|---|---|"]
        for name, st in res["styles"].items():
            g = st["stages"]
            ratio = f"{st['twin_cost_ratio']:.2f}" if st["twin_cost_ratio"] is not None else "-"
            lines.append(f"| {name} | {st['seconds_per_view']:.2f} | {g.get('render_rgb', 0.0):.2f} | "
                         f"{ratio} | {g.get('render_rgb_right', 0.0):.2f} | "
                         f"{g.get('camera_model', 0.0):.2f} |")
    for key in ("twins", "twins_denoised"):
        if key not in res:
            continue
        t, bd = res[key], res[key]["bound"]
        size = f" at {t['resolution'][0]}x{t['resolution'][1]}" if t.get("resolution") else ""
        lines += ["", f"marker twins ({t['views']} views of `default.yaml`{size}, denoiser {t.get('denoiser', 'none')}): "
                      f"full vs influence", "",
                  "| twins | twin cost ratio | seconds per view | labels | twin regions | denoise |", "|---|---|---|---|---|---|"]
        for mode in ("full", "influence"):
            m = t[mode]
            lines.append(f"| {mode} | {m['twin_cost_ratio']:.2f} | {m['seconds_per_view']:.2f} | "
                         f"{m['stages']['labels']:.2f} | {m['stages'].get('twin_regions', 0.0):.2f} | "
                         f"{m['stages'].get('denoise', 0.0):.2f} |")
        lines += ["", f"influence against full (same seed), {bd['twins']} twins: outside the rendered borders mean "
                      f"|diff| {bd['mean_abs_diff_outside']:.3f}/255 (bound 0.1), 99.99th percentile "
                      f"{bd['p9999_abs_diff_outside']:.1f} (bound 4), largest blob above 8/255 "
                      f"{bd['largest_blob_above_8']} px (bound 4), {bd['pixels_above_8_outside']} pixels above 8; "
                      f"inside max {bd['max_abs_diff_inside']} (bound {bd.get('bound_inside', 0)}); meets the bound: "
                      f"{bd['meets_bound']}"]
    if "denoise" in res:
        dn = res["denoise"]
        lines += ["", f"image noise, one view of `default.yaml` at {dn['resolution'][0]}x{dn['resolution'][1]}, against "
                      f"{dn['reference_samples']} samples ({dn['reference_seconds']:.0f} s):", "",
                  "| samples | denoiser | beauty seconds | denoise seconds | PSNR markerless (dB) | "
                  "PSNR fixed-marker twin (dB) |", "|---|---|---|---|---|---|"]
        for r in dn["rows"]:
            lines.append(f"| {r['samples']} | {r['denoiser']} | {r['seconds_render_rgb']:.2f} | "
                         f"{r.get('seconds_denoise', 0.0):.2f} | {r['psnr_rgb']:.2f} | {r['psnr_rgb_marker']:.2f} |")
    if "persistent_data" in res:
        p = res["persistent_data"]
        lines += ["", f"Cycles persistent data ({p['views']} views of one scene): {p['seconds_per_view_off']:.2f} -> "
                      f"{p['seconds_per_view_on']:.2f} s per view (x{p['speedup']:.2f}); output identical: "
                      f"{p['identical_output']}"]
    if "memory" in res:
        mm = res["memory"]
        lines += ["", f"memory, one worker, {mm['scenes']} scenes: RSS {mm['rss_mb_scene10']:.0f} MB at scene 10, "
                      f"at most {mm['rss_mb_max_after_10']:.0f} MB after ({100 * mm['growth_from_scene10']:+.1f} %)"]
    if "scaling" in res:
        lines += ["", "| executor | seconds | speed-up |", "|---|---|---|"]
        for k, v in res["scaling"].items():
            lines.append(f"| {k} | {v.get('seconds', float('nan')):.1f} | {v.get('speedup', float('nan')):.2f} |"
                         if "seconds" in v else f"| {k} | {v['error']} | - |")
    return "\n".join(lines)
