"""How well marker removal works, measured against the markerless twin render.

Regions (per image):
- `m8`: the larger dilated mask, where inpainting writes;
- `influence`: where the marker changes the image: max-channel |marker twin - markerless twin|
  above `INFLUENCE_THRESHOLD` (of 255), opened with a 3x3 square to drop isolated sampling noise,
  plus every exact marker pixel (shadows and reflections outside the masks show up here);
- `image`: the whole image;
- M8 in three parts, to say where the error inside it is: `m8_marker` (the exact marker pixels),
  `m8_effects` (the influence region's other pixels: the marker's shadows and reflections) and
  `m8_untouched` (pixels the marker changes by no more than the threshold: nearly all a method changes
  there is damage).
Per marker, too: each marker's own M8 (its M0 pixels dilated as M8 is), grouped by whether it crosses a
silhouette of the object masks (`mask_visib/`) or lies inside one outline, since the fill across an
object's edge is where removal fails first.
PSNR (dB, peak 255) and mean absolute error are over the region's pixels and channels; SSIM is
skimage's (7x7 window, data_range 255) averaged over the region's pixels.
"""
from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
from skimage.metrics import structural_similarity

from ..bop.dataset import BopDataset, open_dataset
from ..bop.reader import camera_K, find_image, read_depth_mm
from ..errors import DatagenError
from ..fileio import encode_image, read_image, write_bytes_atomic, write_image_atomic, write_json_atomic
from ..guard import check_out
from ..markers.stage import depth_folder, load_masks_record
from ..markers.masks import dilate, project_markers
from .albedo import AlbedoModels, read_albedo, uses_albedo
from .backends import MarkerMasks, get_backend, is_remover, read_regions
from .driver import DEFAULT_BACKEND, DEFAULT_MODE, FAST_PNG, PNG_LEVEL, mask_pair
from .passes import REMOVER_MODE, feather

INFLUENCE_THRESHOLD = 12
REGIONS = ("m8", "influence", "image", "m8_marker", "m8_effects", "m8_untouched")
M8_PARTS = REGIONS[3:]
METHODS = ("raw", "4x", "8x", "paper", "ring", "feather")


def influence_region(marked: np.ndarray, plain: np.ndarray, exact: np.ndarray) -> np.ndarray:
    diff = np.abs(marked.astype(np.int16) - plain.astype(np.int16)).max(-1) > INFLUENCE_THRESHOLD
    diff = cv2.morphologyEx(diff.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0
    return diff | exact


def region_metrics(a: np.ndarray, b: np.ndarray, region: np.ndarray, ssim_map: np.ndarray) -> dict:
    if not region.any():
        return {"psnr": None, "ssim": None, "mae": None, "px": 0}
    d = a[region].astype(np.float64) - b[region].astype(np.float64)
    mse = float((d**2).mean())
    return {"psnr": float(10 * np.log10(255.0**2 / mse)) if mse > 0 else float("inf"),
            "ssim": float(ssim_map[region].mean()), "mae": float(np.abs(d).mean()), "px": int(region.sum())}


def _ssim_map(a, b):
    _, S = structural_similarity(a, b, channel_axis=-1, data_range=255, full=True, win_size=7)
    return S.mean(-1)


def _se(r: dict) -> float:
    """A region's squared error (summed over its pixels, channel-averaged) from its PSNR and pixel count."""
    return 0.0 if not r["px"] or r["psnr"] == float("inf") else r["px"] * 255.0**2 / 10 ** (r["psnr"] / 10)


def _aggregate(rows: list[dict]) -> dict:
    """Pooled over images: PSNR from the pooled MSE, SSIM and MAE pixel-weighted."""
    out = {}
    for reg in REGIONS:
        rs = [r[reg] for r in rows if r[reg]["px"] > 0]
        px = sum(r["px"] for r in rs)
        if not px:
            out[reg] = {"psnr": None, "ssim": None, "mae": None, "px": 0}
            continue
        mse = sum(map(_se, rs)) / px
        out[reg] = {"psnr": float(10 * np.log10(255.0**2 / mse)) if mse > 0 else float("inf"),
                    "ssim": sum(r["ssim"] * r["px"] for r in rs) / px,
                    "mae": sum(r["mae"] * r["px"] for r in rs) / px, "px": px}
    return out


def fidelity_report(dataset: str | Path | BopDataset, out_dir: str | Path, split: str = "train_pbr", variant: str = "marker",
                    backends=("telea", "ns", "biharmonic", "fsr"), max_images: int | None = None,
                    lama_weights: str | None = None, device: str = "auto", sheet_images: int = 4,
                    remover: str | None = None) -> dict:
    """Hole backends are measured in every pass mode; a remover (learned) in its one mode, 'joint'.
    `dataset`: a folder, or the BopDataset handle a command has open on it (its scenes and labels)."""
    data = open_dataset(dataset)
    dataset, out_dir = data.root, check_out(out_dir, "--out")
    rec = load_masks_record(dataset, split, variant)
    f4, f8 = mask_pair(rec)
    fns = {b: get_backend(b, lama_weights=lama_weights, remover=remover, device=device) for b in backends}
    for fn in fns.values():
        if is_remover(fn):
            fn.check_masks(rec["dilations"], rec["element"], dataset / "masks.json")
    per_image, ious, recall_hit, recall_all, sheet_rows = [], [], 0, 0, []
    by_marker: dict[str, dict[str, list]] = {}  # method -> group -> [squared error, values, markers]
    equal_paper_8x = {b: [] for b, fn in fns.items() if not is_remover(fn)}
    seconds = {b: {m: 0.0 for m in ((REMOVER_MODE,) if is_remover(fn) else METHODS[1:])} for b, fn in fns.items()}
    models = AlbedoModels(dataset / "models")
    parts = {"read": 0.0, "write": 0.0}  # shared by every method
    for sd in data.scenes(split):
        if not (sd / "rgb").is_dir() or not (sd / f"rgb_{variant}").is_dir():
            raise DatagenError(f"{sd}: fidelity needs the markerless twin rgb/ and rgb_{variant}/ (a datagen render)")
        gt, cams, smark = data.gt(sd), data.camera(sd), data.markers(sd)
        for im_key in sorted(gt, key=int):
            if max_images is not None and len(per_image) >= max_images:
                break
            im = int(im_key)
            plain = read_image(find_image(sd, "rgb", im))
            exact = read_image(sd / f"mask_{variant}" / f"{im:06d}.png", unchanged=True) > 0
            t0 = time.perf_counter()  # what `datagen inpaint` reads per image (its 'read' part)
            marked_p = find_image(sd, f"rgb_{variant}", im)
            marked = read_image(marked_p)
            m4 = read_image(sd / f4 / f"{im:06d}.png", unchanged=True) > 0
            m8 = read_image(sd / f8 / f"{im:06d}.png", unchanged=True) > 0
            m0_p = sd / rec["folders"][0] / f"{im:06d}.png"
            m0 = read_image(m0_p, unchanged=True) > 0 if m0_p.is_file() else None
            objects = read_regions(sd, im, len(gt[im_key])) if any(map(is_remover, fns.values())) else None
            t_read = time.perf_counter() - t0
            t0 = time.perf_counter()  # and writes: the PNG encoding of a result
            encode_image(marked, marked_p.suffix, png_level=PNG_LEVEL, fast_png=FAST_PNG)
            t_write = time.perf_counter() - t0
            parts["read"] += t_read
            parts["write"] += t_write
            # M0 against the exact marker masks, marker by marker
            K, ds = camera_K(cams, im_key, sd / "scene_camera.json")
            depth = read_depth_mm(find_image(sd, depth_folder(sd, variant), im), ds)
            lst = smark[im_key][variant]
            centers = np.array([m["center_cam"] for m in lst], float).reshape(-1, 3)
            _, ids0 = project_markers(K, centers, [m["radius"] for m in lst], depth, ds, rec["depth_tol_rel"])
            ids_exact_p = sd / f"mask_{variant}_id" / f"{im:06d}.png"
            ids_exact = read_image(ids_exact_p, unchanged=True) if ids_exact_p.is_file() else None
            if ids_exact is not None:
                for m in lst:
                    e = ids_exact == m["marker_id"] + 1
                    if e.sum() >= 20:
                        p = ids0 == m["marker_id"] + 1
                        ious.append(float((e & p).sum() / (e | p).sum()))
            recall_hit += int((m4 & exact).sum())
            recall_all += int(exact.sum())
            infl = influence_region(marked, plain, exact)
            regions = {"m8": m8, "influence": infl, "image": np.ones_like(m8), "m8_marker": m8 & exact,
                       "m8_effects": m8 & infl & ~exact, "m8_untouched": m8 & ~infl}
            row = {"image": f"{sd.name}/{im:06d}", "methods": {}}
            S = _ssim_map(marked, plain)  # once per image and method, for all its regions
            row["methods"]["raw"] = {reg: region_metrics(marked, plain, r, S) for reg, r in regions.items()}
            results, outs = {}, {"raw": marked}
            for b, fn in fns.items():
                if is_remover(fn):
                    if m0 is None:
                        raise DatagenError(f"{m0_p}: M0 missing (the {b} backend reads it); rerun `datagen masks`")
                    t0 = time.perf_counter()  # the albedo prior's ray casting is part of the remover's time
                    albedo = (read_albedo(models, gt[im_key], K, objects, m0, fn.albedo_margin(m0),
                                          where=f"{sd / 'scene_gt.json'}: image {im}")
                              if uses_albedo(fn.config) else None)  # None without regions
                    out = fn.remove(marked, MarkerMasks(m0, m4, m8, objects, albedo))
                    seconds[b][REMOVER_MODE] += time.perf_counter() - t0 + t_read + t_write
                    S = _ssim_map(out, plain)
                    row["methods"][f"{b}/{REMOVER_MODE}"] = {reg: region_metrics(out, plain, rg, S)
                                                             for reg, rg in regions.items()}
                    results[b] = {"4x": out, REMOVER_MODE: out}
                    outs[f"{b}/{REMOVER_MODE}"] = out
                    continue
                # the paper's pass 1 is the 4x-only result; the ring pass refines the same pass 1
                r, t = {}, {}
                for key, src, hole in (("4x", None, m4), ("8x", None, m8), ("paper", "4x", m8), ("ring", "4x", m8 & ~m4)):
                    t0 = time.perf_counter()
                    r[key] = fn(marked if src is None else r[src], hole)
                    t[key] = time.perf_counter() - t0 + (t[src] if src else 0.0)
                t0 = time.perf_counter()
                r["feather"] = feather(r["4x"], r["paper"], m4, m8)
                t["feather"] = time.perf_counter() - t0 + t["paper"]
                for key in r:
                    seconds[b][key] += t[key] + t_read + t_write
                    S = _ssim_map(r[key], plain)
                    row["methods"][f"{b}/{key}"] = {reg: region_metrics(r[key], plain, rg, S)
                                                   for reg, rg in regions.items()}
                equal_paper_8x[b].append(bool(np.array_equal(r["paper"], r["8x"])))
                results[b] = r
                outs.update({f"{b}/{key}": img for key, img in r.items()})
            silhouettes = objects if objects is not None else read_regions(sd, im, len(gt[im_key]))
            if silhouettes is not None:
                _add_markers(by_marker, outs, plain, ids0, [m["marker_id"] for m in lst], silhouettes, rec)
            per_image.append(row)
            if len(sheet_rows) < sheet_images and exact.sum() > 0:
                shown = DEFAULT_BACKEND if DEFAULT_BACKEND in results else backends[0]
                mode = REMOVER_MODE if REMOVER_MODE in results[shown] else DEFAULT_MODE
                sheet_rows.append(_sheet_row(marked, m0_overlay(marked, ids0 > 0, m4, m8), results[shown]["4x"],
                                             results[shown][mode], plain, m8, row["image"], f"{shown}/{mode}"))
    if not per_image:
        raise DatagenError(f"{dataset / split}: no images to measure")
    methods = list(per_image[0]["methods"])
    summary = {m: _aggregate([r["methods"][m] for r in per_image]) for m in methods}
    report = {
        "dataset": str(dataset), "split": split, "variant": variant, "images": len(per_image),
        "masks": {"dilations": rec["dilations"], "element": rec["element"], "depth_tol_rel": rec["depth_tol_rel"]},
        "influence_threshold": INFLUENCE_THRESHOLD,
        "m0_iou": {"mean": float(np.mean(ious)) if ious else None, "min": float(np.min(ious)) if ious else None,
                   "markers": len(ious)},
        "m4_recall": recall_hit / recall_all if recall_all else None,
        "paper_equals_8x": {b: {"all_images": all(v), "fraction": float(np.mean(v))} for b, v in
                            equal_paper_8x.items()},
        # `datagen inpaint`'s per-image measurement: reading, the removal (prior included), the PNG encoding
        "seconds_per_image": {b: {m: s / len(per_image) for m, s in d.items()} for b, d in seconds.items()},
        "seconds_per_image_read_write": {k: v / len(per_image) for k, v in parts.items()},
        "summary": summary,
        "markers_by_silhouette": {m: {g: {"markers": v[2], "psnr": _psnr(v[0], v[1])} for g, v in d.items()}
                                  for m, d in by_marker.items()},
        "per_image": per_image,
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(out_dir / "fidelity.json", report)
    write_bytes_atomic(out_dir / "fidelity.md", markdown(report).encode())
    if sheet_rows:
        w = max(r.shape[1] for r in sheet_rows)
        write_image_atomic(out_dir / "fidelity_sheet.png",
                           np.concatenate([np.pad(r, ((0, 0), (0, w - r.shape[1]), (0, 0))) for r in sheet_rows]))
    return report


def _add_markers(acc: dict, outs: dict, plain, ids0, marker_ids, silhouettes, rec) -> None:
    """Each visible marker's squared error inside its own M8, per method, added to its group: 'across' where
    that M8 holds more than one label of the object masks (an object's edge, or two objects), else 'inside'."""
    for mid in marker_ids:
        own = ids0 == mid + 1
        if not own.any():
            continue
        o8 = dilate(own, rec["dilations"][1], rec["element"])
        group = "across" if len(np.unique(silhouettes[o8])) > 1 else "inside"
        ref = plain[o8].astype(np.float64)
        for m, img in outs.items():
            g = acc.setdefault(m, {"across": [0.0, 0, 0], "inside": [0.0, 0, 0]})[group]
            g[0] += float(((img[o8] - ref) ** 2).sum())
            g[1] += ref.size
            g[2] += 1


def _psnr(se: float, n: int) -> float | None:
    return None if not n else (float(10 * np.log10(255.0**2 * n / se)) if se > 0 else float("inf"))


def m0_overlay(img, m0, m4, m8):
    out = img.copy()
    out[m8 & ~m4] = (0.5 * out[m8 & ~m4] + [0, 0, 127]).astype(np.uint8)
    out[m4 & ~m0] = (0.5 * out[m4 & ~m0] + [0, 127, 0]).astype(np.uint8)
    out[m0] = (0.4 * out[m0] + [153, 0, 0]).astype(np.uint8)
    return out


def _sheet_row(marked, overlay, p1, p2, plain, m8, label, backend, size=200):
    """Crops around the markers: marker image, M0/M4/M8, pass 1, pass 2, twin, error heat map."""
    ys, xs = np.nonzero(m8)
    cy, cx = int(ys.mean()), int(xs.mean())
    H, W = m8.shape
    h = min(size, H, W)
    y0, x0 = int(np.clip(cy - h // 2, 0, H - h)), int(np.clip(cx - h // 2, 0, W - h))
    err = np.abs(p2.astype(np.int16) - plain.astype(np.int16)).max(-1)
    heat = cv2.cvtColor(cv2.applyColorMap(np.clip(err * 4, 0, 255).astype(np.uint8), cv2.COLORMAP_INFERNO),
                        cv2.COLOR_BGR2RGB)
    tiles = []
    for name, t in (("marker", marked), ("M0/M4/M8", overlay), ("pass 1 (M4)", p1), (backend, p2),
                    ("twin", plain), ("|err| x4", heat)):
        c = t[y0:y0 + h, x0:x0 + h]
        c = cv2.resize(c, (size, size), interpolation=cv2.INTER_NEAREST)
        cv2.putText(c, name, (3, 12), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(c)
    row = np.concatenate(tiles, axis=1)
    cv2.putText(row, label, (3, size - 5), cv2.FONT_HERSHEY_SIMPLEX, 0.38, (255, 255, 0), 1, cv2.LINE_AA)
    return row


def _share(s: dict, part: str) -> float:
    """A part's share of the squared error inside M8, from the pooled PSNRs and pixel counts."""
    return _se(s[part]) / _se(s["m8"]) if _se(s["m8"]) else 0.0


def _fmt(x, nd=2):
    return "-" if x is None else ("inf" if x == float("inf") else f"{x:.{nd}f}")


def markdown(rep: dict) -> str:
    lines = ["# Inpainting fidelity against the markerless twin", "",
             f"{rep['images']} images of {rep['dataset']} ({rep['split']}, variant {rep['variant']}); masks: "
             f"dilations {rep['masks']['dilations']} ({rep['masks']['element']}).", "",
             f"- M0 vs exact marker masks: mean IoU {_fmt(rep['m0_iou']['mean'], 3)} (min "
             f"{_fmt(rep['m0_iou']['min'], 3)}) over {rep['m0_iou']['markers']} markers with >= 20 px",
             f"- M4 recall of exact marker pixels: {_fmt(rep['m4_recall'], 4)}",
             "- paper double pass equals a single 8x pass pixel for pixel: " + ", ".join(
                 f"{b}: {'yes' if v['all_images'] else 'no'} ({v['fraction']:.0%} of images)"
                 for b, v in rep["paper_equals_8x"].items()), "",
             "| method | PSNR M8 | SSIM M8 | MAE M8 | PSNR influence | SSIM influence | PSNR image | SSIM image |",
             "|---|---|---|---|---|---|---|---|"]
    for m, s in rep["summary"].items():
        lines.append(f"| {m} | {_fmt(s['m8']['psnr'])} | {_fmt(s['m8']['ssim'], 4)} | {_fmt(s['m8']['mae'])} | "
                     f"{_fmt(s['influence']['psnr'])} | {_fmt(s['influence']['ssim'], 4)} | "
                     f"{_fmt(s['image']['psnr'])} | {_fmt(s['image']['ssim'], 4)} |")
    lines += ["", "Inside M8 by part, PSNR (the part's share of the method's squared error inside M8): the marker's "
              "pixels, its shadows and reflections (the influence region's other pixels), and the pixels it does not "
              "change:", "", "| method | marker | shadows, reflections | untouched |", "|---|---|---|---|"]
    for m, s in rep["summary"].items():
        lines.append(f"| {m} | " + " | ".join(f"{_fmt(s[p]['psnr'])} ({_share(s, p):.0%})" for p in M8_PARTS) + " |")
    by = rep.get("markers_by_silhouette") or {}
    if by:
        lines += ["", "Per marker, PSNR inside its own M8 (markers in brackets): across a silhouette of the object "
                  "masks, or inside one outline:", "", "| method | across a silhouette | inside an outline |", "|---|---|---|"]
        for m, d in by.items():
            lines.append(f"| {m} | {_fmt(d['across']['psnr'])} ({d['across']['markers']}) | "
                         f"{_fmt(d['inside']['psnr'])} ({d['inside']['markers']}) |")
    rw = rep.get("seconds_per_image_read_write", {})
    lines += ["", "Seconds per image as `datagen inpaint` counts them (its read, prior, remove and write parts: "
              f"reading the image and masks, {rw.get('read', 0):.3f} s; the hole filling, or a remover's albedo prior "
              f"and removal, the first image's set-up included; the PNG encoding, {rw.get('write', 0):.3f} s); its "
              "end-to-end figure adds loading the model and planning:", ""]
    for b, d in rep["seconds_per_image"].items():
        lines.append(f"- {b}: " + ", ".join(f"{m} {s:.3f}" for m, s in d.items()))
    return "\n".join(lines) + "\n"
