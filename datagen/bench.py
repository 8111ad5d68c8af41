"""`datagen bench`: measured speed of the stages, reported as rates and per-stage breakdowns.

Timing belongs here, not in tests. The render breakdown is read from the dataset's own
scene_timings.json (written while rendering); masks and inpainting are timed here on its images.
"""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .bop.reader import camera_K, find_image, list_scenes, read_depth_mm
from .fileio import read_image, read_json, write_bytes_atomic, write_json_atomic
from .inpaint.backends import get_backend
from .inpaint.passes import run_passes
from .mask_stage import depth_folder, image_folder
from .masking import dilate, project_markers


def bench_render(dataset: Path, split: str = "train_pbr") -> dict:
    rows = [read_json(sd / "scene_timings.json") for sd in list_scenes(dataset / split)
            if (sd / "scene_timings.json").is_file()]
    views = sum(r["views"] for r in rows)
    per_view = {k: sum(r[k] for r in rows) / views for k in rows[0] if k != "views"} if rows else {}
    per_view["total"] = sum(per_view.values())
    cycles = sum(v for k, v in per_view.items() if k.startswith("render_rgb"))
    return {"scenes": len(rows), "views": views, "seconds_per_view": per_view,
            "twin_cost_ratio": cycles / per_view["render_rgb"] if per_view.get("render_rgb") else None,
            "overhead_ratio": per_view["total"] / cycles if cycles else None}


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


def run_bench(dataset: Path, out: Path) -> dict:
    dataset = Path(dataset)
    res = {"dataset": str(dataset), "render": bench_render(dataset), "masks_inpaint": bench_masks_inpaint(dataset)}
    out.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out / "bench.json", res)
    r, m = res["render"], res["masks_inpaint"]
    lines = ["# datagen bench", "", f"dataset: {dataset} ({r['scenes']} scenes, {r['views']} views)", "",
             "| stage | seconds per view |", "|---|---|"]
    lines += [f"| {k} | {v:.3f} |" for k, v in r["seconds_per_view"].items()]
    lines += ["", f"- three twins / one render (Cycles time): {r['twin_cost_ratio']:.2f}",
              f"- total wall / Cycles render time (overhead ratio): {r['overhead_ratio']:.2f}", "",
              f"masks + double-pass {m['backend']} at {m['resolution']}, {m['markers_per_image']:.1f} markers/image: "
              f"{m['masks_ms_per_image']:.1f} ms masks + {m['inpaint_ms_per_image']:.1f} ms inpaint = "
              f"{m['images_per_second']:.1f} images/s"]
    write_bytes_atomic(out / "bench.md", ("\n".join(lines) + "\n").encode())
    return res
