"""`datagen bench`'s run: every measurement into OUT/bench.json, and bench.md for a reader."""
from __future__ import annotations

from pathlib import Path

from ..bop.dataset import open_dataset
from ..fileio import write_bytes_atomic, write_json_atomic
from ..guard import check_out
from .dataset import (bench_inpaint_command, bench_masks_inpaint, bench_raycast_labels, bench_remover_cores,
                      bench_render)
from .renders import (bench_denoise, bench_memory, bench_persistent, bench_remover_markers, bench_scaling,
                      bench_styles, bench_twins)


def run_bench(dataset: Path, out: Path, recipe: Path | None = None, tiny: Path | None = None,
              quick: bool = False) -> dict:
    """Every measurement; `quick` skips the ones that render (twins, memory, scaling)."""
    dataset, out = Path(dataset), check_out(out, "--out")
    root = Path(__file__).resolve().parents[2] / "blender_scenes"
    recipe = recipe or root / "default.yaml"
    tiny = tiny or root / "tiny.yaml"
    from ..inpaint.learned import DEFAULT_MODEL
    data = open_dataset(dataset)  # one handle for the stages timed in this process
    res = {"dataset": str(dataset), "render": bench_render(data), "masks_inpaint": bench_masks_inpaint(data),
           "remover": bench_masks_inpaint(data, backend="learned") if DEFAULT_MODEL.is_file() else None,
           "remover_two": bench_remover_cores(dataset) if DEFAULT_MODEL.is_file() else None,
           "inpaint_command": bench_inpaint_command(dataset, out) if DEFAULT_MODEL.is_file() else None,
           "raycast_labels": bench_raycast_labels(data)}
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
