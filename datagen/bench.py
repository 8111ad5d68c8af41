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
from .inpaint.backends import get_backend
from .inpaint.passes import run_passes
from .markers.stage import depth_folder, image_folder
from .markers.masks import dilate, project_markers


def bench_render(dataset: Path, split: str = "train_pbr") -> dict:
    rows = [read_json(sd / "scene_timings.json") for sd in list_scenes(dataset / split)
            if (sd / "scene_timings.json").is_file()]
    views = sum(r["views"] for r in rows)
    per_view = {k: sum(r[k] for r in rows) / views for k in rows[0] if k not in ("views", "device")} if rows else {}
    per_view["total"] = sum(per_view.values())
    beauty = sum(v for k, v in per_view.items() if k.startswith("render_rgb"))
    cycles = beauty + per_view.get("labels", 0.0)  # the label renders (masks, depth) are Cycles renders too
    return {"scenes": len(rows), "views": views, "seconds_per_view": per_view,
            "twin_cost_ratio": beauty / per_view["render_rgb"] if per_view.get("render_rgb") else None,
            "cycles_seconds_per_view": cycles,
            "overhead_ratio": per_view["total"] / cycles if cycles else None,
            "overhead_ratio_beauty_only": per_view["total"] / beauty if beauty else None,
            "label_render_share": per_view.get("labels", 0.0) / cycles if cycles else None}


def bench_masks_inpaint(dataset: Path, split: str = "train_pbr", variant: str = "marker",
                        backend: str = "telea", max_images: int = 40) -> dict:
    fn = get_backend(backend)
    t_mask = t_inp = 0.0
    n = markers = 0
    for sd in list_scenes(dataset / split):
        cams = read_json(sd / "scene_camera.json")
        smark = read_json(sd / "scene_markers.json")
        for im_key in sorted(cams, key=int):
            if n >= max_images:
                break
            im = int(im_key)
            img = read_image(find_image(sd, image_folder(sd, variant), im))
            K, ds = camera_K(cams, im_key, sd / "scene_camera.json")
            depth = read_depth_mm(find_image(sd, depth_folder(sd, variant), im), ds)
            lst = smark[im_key][variant]
            t0 = time.perf_counter()
            m0, _ = project_markers(K, np.array([m["center_cam"] for m in lst]).reshape(-1, 3),
                                    [m["radius"] for m in lst], depth, ds)
            m4, m8 = dilate(m0, 4), dilate(m0, 8)
            t1 = time.perf_counter()
            run_passes(img, m4, m8, fn, "paper")
            t2 = time.perf_counter()
            t_mask += t1 - t0
            t_inp += t2 - t1
            n += 1
            markers += len(lst)
    return {"images": n, "markers_per_image": markers / max(n, 1), "backend": backend,
            "masks_ms_per_image": 1000 * t_mask / max(n, 1), "inpaint_ms_per_image": 1000 * t_inp / max(n, 1),
            "images_per_second": n / (t_mask + t_inp) if n else None,
            "resolution": list(img.shape[1::-1]) if n else None}


def bench_twins(recipe: Path, out: Path, margin: int = 32, scenes: int = 1, views: int = 3) -> dict:
    """Cheaper twins against full twin renders of the same views: error outside and inside the
    composited region, and the time saved."""
    from .render.runner import render_dataset, twin_region
    full, cheap = out / "twins_full", out / f"twins_margin{margin}"
    kw = dict(scenes=scenes, views=views, progress=False, sheet=False)
    render_dataset(recipe, full, **kw)
    render_dataset(recipe, cheap, overrides={"render.twin_margin_px": margin}, **kw)
    outside, inside, worst_out = [], [], 0.0
    for sd in list_scenes(full / "train_pbr"):
        sc = cheap / "train_pbr" / sd.name
        for im_key in sorted(read_json(sd / "scene_gt.json"), key=int):
            im = int(im_key)
            for v in ("marker", "markeraug"):
                a = read_image(find_image(sd, f"rgb_{v}", im)).astype(float)
                b = read_image(find_image(sc, f"rgb_{v}", im)).astype(float)
                mk = read_image(sd / f"mask_{v}" / f"{im:06d}.png", unchanged=True) > 0
                reg = np.zeros(mk.shape, bool)
                box = twin_region(mk, margin)
                if box:
                    reg[box[1]:box[3], box[0]:box[2]] = True
                d = np.abs(a - b).max(-1)
                if (~reg).any():
                    outside.append(float(d[~reg].mean()))
                    worst_out = max(worst_out, float(d[~reg].max()))
                if reg.any():
                    inside.append(float(d[reg].mean()))
    tf, tc = bench_render(full), bench_render(cheap)
    return {"margin_px": margin, "views": tf["views"],
            "mean_abs_diff_outside": float(np.mean(outside)) if outside else 0.0, "max_abs_diff_outside": worst_out,
            "mean_abs_diff_inside": float(np.mean(inside)) if inside else 0.0,
            "twin_cost_ratio_full": tf["twin_cost_ratio"], "twin_cost_ratio_cheap": tc["twin_cost_ratio"],
            "seconds_per_view_full": tf["seconds_per_view"]["total"],
            "seconds_per_view_cheap": tc["seconds_per_view"]["total"]}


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
            if f.is_file() and f.name != "scene_timings.json":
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
    res = {"dataset": str(dataset), "render": bench_render(dataset), "masks_inpaint": bench_masks_inpaint(dataset)}
    if not quick:
        res["twins"] = bench_twins(recipe, out)
        res["persistent_data"] = bench_persistent(recipe, out)
        res["memory"] = bench_memory(tiny, out)
        res["scaling"] = bench_scaling(tiny, out)
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "bench.json", res)
    write_bytes_atomic(out / "bench.md", (markdown(res) + "\n").encode())
    return res


def markdown(res: dict) -> str:
    r, m = res["render"], res["masks_inpaint"]
    lines = ["# datagen bench", "", f"dataset: {res['dataset']} ({r['scenes']} scenes, {r['views']} views)", "",
             "| stage | seconds per view |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in r["seconds_per_view"].items()]
    lines += ["", f"- three twins / one render (Cycles time): {r['twin_cost_ratio']:.2f}",
              f"- total wall / Cycles render time (overhead ratio): {r['overhead_ratio']:.3f} (the label renders, "
              f"{100 * r['label_render_share']:.0f} % of Cycles time, counted as Cycles; against the beauty renders "
              f"alone {r['overhead_ratio_beauty_only']:.2f})", "",
              f"masks + double-pass {m['backend']} at {m['resolution']}, {m['markers_per_image']:.1f} markers/image: "
              f"{m['masks_ms_per_image']:.1f} ms masks + {m['inpaint_ms_per_image']:.1f} ms inpaint = "
              f"{m['images_per_second']:.1f} images/s"]
    if "twins" in res:
        t = res["twins"]
        lines += ["", f"cheaper twins (margin {t['margin_px']} px, {t['views']} views): twin cost ratio "
                      f"{t['twin_cost_ratio_full']:.2f} -> {t['twin_cost_ratio_cheap']:.2f}, seconds per view "
                      f"{t['seconds_per_view_full']:.2f} -> {t['seconds_per_view_cheap']:.2f}; difference from the "
                      f"full twin outside the region: mean {t['mean_abs_diff_outside']:.3f}, max "
                      f"{t['max_abs_diff_outside']:.0f} (of 255); inside: mean {t['mean_abs_diff_inside']:.3f}"]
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
