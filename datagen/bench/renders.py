"""Benchmarks that render their own small datasets: twin modes and their bound, room styles, denoising,
persistent data, memory over many scenes, scaling over processes, and the remover on 10 markers."""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..bop.reader import find_image, list_scenes
from ..fileio import read_image, read_json
from ..recipe import load_recipe
from .dataset import bench_masks_inpaint, bench_remover_cores, bench_render


def bench_remover_markers(recipe: Path, out: Path, count: int = 10, scenes: int = 2, views: int = 10) -> dict:
    """The default remover at `count` random markers per target (markeraug twin of a render of the recipe
    at 4 samples, which removal does not care about): 1 process and 2 concurrent ones."""
    from ..render.runner import render_dataset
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

    from ..markers.influence import boxes_mask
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
    from ..render.runner import render_dataset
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
    from ..render.runner import render_dataset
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

    from ..render.runner import render_dataset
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


def bench_persistent(recipe: Path, out: Path, scenes: int = 1, views: int = 4) -> dict:
    """Cycles persistent data on and off for the same scenes: render time per view, and whether the
    images and labels stay identical."""
    from ..render.runner import render_dataset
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
    from ..render.runner import render_dataset
    s = render_dataset(recipe, out / "memory", scenes=scenes, views=1, progress=False, sheet=False, workers=1,
                       max_scenes_per_worker=10**6)
    rss = s["rss_mb_per_scene"]
    ref = rss[9] if len(rss) > 9 else rss[0]
    return {"scenes": len(rss), "rss_mb_scene10": ref, "rss_mb_max_after_10": max(rss[9:] or rss),
            "growth_from_scene10": max(rss[9:] or rss) / ref - 1, "rss_mb": rss}


def bench_scaling(recipe: Path, out: Path, scenes: int = 4, resolution=(160, 120)) -> dict:
    """Wall time of the same scenes with 1 worker (all threads), 2 workers (1 thread each) and Ray."""
    import shutil
    from ..render.runner import render_dataset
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
