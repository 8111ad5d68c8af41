"""Where a model's error is, stage by stage: the maps it predicts (visible mask, object coordinates), then
the pose (rotation; translation across the image and in depth), per object, on a split with labels.

Run on a real split beside held-out renders of the same objects, the figures say where transfer fails:
a mask IoU that drops says the network does not find the object (appearance, occlusion); coordinates
that drop with a good mask say it does not read the surface; a depth error far above the image-plane
one says scale (the camera, the object's size in pixels). The visible masks come from the split's
mask_visib where it has one (renders), else they are ray-cast from every annotated object of the image and
the nearest surface kept (occluders that are not annotated are missed: the mask is then too large). A real
split seen through real-test's view is always ray-cast: the view keeps its images and labels, not its masks.
"""
from __future__ import annotations

import cv2
import numpy as np
import torch

from ..bop.dataset import BopDataset
from ..bop.reader import camera_K
from .coords import CoordCache, closest_symmetric, load_models, patch_affine, warp_targets
from .data import ImageCache, Item, crop_affine, crop_box, load_items
from .gdr import MAP, gdr_sample

DEPTH_TOL_MM = 0.5  # a surface point is visible where it is this close to the nearest annotated surface
STAGE_FIELDS = ("rot_deg", "txy_mm", "tz_mm", "tz_bias_mm", "mask_iou", "coord_mm")


def image_masks(coords: CoordCache, insts: list[tuple], shape: tuple[int, int]) -> list[tuple]:
    """Per annotated instance of one image, (obj_id, K, R, t) each: (Targets, visible patch) with the patch
    aligned to the Targets, 1 where the instance's surface is the nearest annotated one. Objects without a
    model in `coords` neither get a mask nor hide others (None in their place)."""
    H, W = shape
    zbuf = np.full((H, W), np.inf)
    cast = []
    for o, K, R, t in insts:
        if o not in coords.models:
            cast.append(None)
            continue
        tg = coords.get(o, K, R, t, (H, W))
        Rs, ts = closest_symmetric(K, R, t, coords.models[o].syms)
        z = (coords.models[o].denormalise(tg.xyz.reshape(-1, 3)) @ Rs.T + ts)[:, 2].reshape(tg.mask.shape)
        z = np.where(tg.mask > 0, z, np.inf)
        ys, xs = np.mgrid[tg.y0:tg.y0 + z.shape[0], tg.x0:tg.x0 + z.shape[1]]
        inside = (ys >= 0) & (ys < H) & (xs >= 0) & (xs < W)
        np.minimum.at(zbuf, (ys[inside], xs[inside]), z[inside])
        cast.append((tg, z, ys, xs, inside))
    out = []
    for c in cast:
        if c is None:
            out.append(None)
            continue
        tg, z, ys, xs, inside = c
        near = np.full(z.shape, np.inf)
        near[inside] = zbuf[ys[inside], xs[inside]]
        out.append((tg, ((z <= near + DEPTH_TOL_MM) & np.isfinite(z)).astype(np.float32)))
    return out


def full_image(patch: np.ndarray, tg, shape: tuple[int, int]) -> np.ndarray:
    """A patch aligned to `tg` (Targets) placed in an image of `shape`, uint8 0/255 (a BOP mask PNG)."""
    H, W = shape
    out = np.zeros((H, W), np.uint8)
    y0, x0 = tg.y0, tg.x0
    h, w = patch.shape
    ya, xa, yb, xb = max(0, y0), max(0, x0), min(H, y0 + h), min(W, x0 + w)
    if ya < yb and xa < xb:
        out[ya:yb, xa:xb] = (patch[ya - y0:yb - y0, xa - x0:xb - x0] > 0) * 255
    return out


def _visible(ds: BopDataset, split: str, items: list[Item], cache: CoordCache, images: ImageCache) -> dict:
    """{(scene, im, inst): visible patch aligned with the instance's Targets} for the images of `items`
    (image_masks over every annotated instance of each)."""
    wanted = {(it.scene_id, it.im_id): it.image for it in items}
    out = {}
    for sd in ds.scenes(split):
        gt, cams = ds.gt(sd), ds.camera(sd)
        for (scene, im), image in wanted.items():
            if scene != int(sd.name):
                continue
            K, _ = camera_K(cams, str(im), sd / "scene_camera.json")
            insts = [(int(g["obj_id"]), K, np.array(g["cam_R_m2c"], float).reshape(3, 3),
                      np.array(g["cam_t_m2c"], float)) for g in gt[str(im)]]
            for n, got in enumerate(image_masks(cache, insts, images.get(image).shape[:2])):
                if got is not None:
                    out[scene, im, n] = got[1]
    return out


class SplitTruth:
    """What map_errors needs of a split whatever the run: its target items, models, images and true visible
    masks (ray-cast once, shared by every run scored on it)."""

    def __init__(self, dataset: BopDataset, split: str):
        self.dataset, self.split = dataset, split
        self.items = load_items(dataset, split, targets_only=True)
        self.models = load_models(dataset, sorted({it.obj_id for it in self.items}))
        self.coords, self.images = CoordCache(self.models, None), ImageCache()
        self.has_masks = all((it.image.parent.parent / "mask_visib").is_dir() for it in self.items)
        self.ray_cast = {} if self.has_masks else _visible(dataset, split, self.items, self.coords, self.images)


def map_errors(model, truth: SplitTruth, obj_index: dict[int, int], diameters: dict, dev) -> dict:
    """Per target instance of the split: the IoU of the predicted visible mask (logit > 0) with the true one
    and the mean distance (mm) between predicted and true object coordinates over the true visible pixels,
    both on the network's MAP x MAP maps of the box's crop (no test-time views)."""
    items = [it for it in truth.items if it.obj_id in obj_index]
    models, coords, images = truth.models, truth.coords, truth.images
    has_masks, ray_cast = truth.has_masks, truth.ray_cast
    out = {}
    for b0 in range(0, len(items), 64):
        chunk = items[b0:b0 + 64]
        xs = [gdr_sample(it, images, None, models[it.obj_id], diameters[it.obj_id], None, crop=model.crop)[0]
              for it in chunk]
        with torch.inference_mode():
            xyz, logit, _, _ = (v.cpu().numpy() for v in model(torch.from_numpy(np.stack(xs)).to(dev),
                                                                torch.tensor([obj_index[it.obj_id] for it in chunk],
                                                                             device=dev)))
        for j, it in enumerate(chunk):
            img_shape = images.get(it.image).shape[:2]
            c, s = crop_box(it.box)
            A = crop_affine(c, s, MAP)
            tg = coords.get(it.obj_id, it.K, it.R, it.t, img_shape)
            true_xyz, full = warp_targets(tg, A, MAP)
            if has_masks:
                vis = cv2.warpAffine(images.mask(it), A, (MAP, MAP), flags=cv2.INTER_NEAREST,
                                     borderMode=cv2.BORDER_CONSTANT) * full
            else:
                vis = cv2.warpAffine(ray_cast[it.scene_id, it.im_id, it.inst], patch_affine(tg, A), (MAP, MAP),
                                     flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT) * full
            true_m, pred_m = vis > 0, logit[j] > 0
            union = (true_m | pred_m).sum()
            iou = float((true_m & pred_m).sum() / union) if union else None
            m = models[it.obj_id]
            err = (float(np.linalg.norm(m.denormalise(xyz[j].transpose(1, 2, 0)[true_m])
                                        - m.denormalise(true_xyz.transpose(1, 2, 0)[true_m]), axis=1).mean())
                   if true_m.any() else None)
            out[it.scene_id, it.im_id, it.obj_id, it.inst] = {"mask_iou": iou, "coord_mm": err}
    return out


def stage_table(rows: list[dict]) -> dict:
    """Medians of the stage errors (the mean for IoU and the depth bias) over instances, where defined."""
    got = {"instances": len(rows)}
    for f in STAGE_FIELDS:
        v = np.array([r[f] for r in rows if r.get(f) is not None], float)
        got[f] = None if not len(v) else float(v.mean() if f in ("mask_iou", "tz_bias_mm") else np.median(v))
    return got


def stage_errors(instances: list[dict], maps: dict | None) -> dict:
    """{"overall": table, "per_object": {obj: table}}: the pose errors by stage of evaluate's instance records
    (re_sym, txy, tz) and, when `maps` is given (map_errors, keyed by scene, image, object and the instance's
    index in scene_gt.json: evaluate's `inst`), the map errors of the same instances."""
    rows: dict[int, list] = {}
    for r in instances:
        row = {} if r.get("re_sym") is None else {"rot_deg": r["re_sym"], "txy_mm": r["txy"], "tz_mm": abs(r["tz"]),
                                                  "tz_bias_mm": r["tz"]}
        if maps is not None:
            row |= maps.get((r["scene_id"], r["im_id"], r["obj_id"], r["inst"]), {})
        rows.setdefault(r["obj_id"], []).append(row)
    return {"overall": stage_table([x for v in rows.values() for x in v]),
            "per_object": {str(o): stage_table(v) for o, v in sorted(rows.items())}}


STAGE_HEAD = {"rot_deg": "rotation (deg)", "txy_mm": "across the image (mm)", "tz_mm": "depth (mm)",
              "tz_bias_mm": "depth bias (mm)", "mask_iou": "mask IoU", "coord_mm": "coordinates (mm)"}


def _seed_mean(tables: list[dict]) -> dict:
    """Each stage figure's mean over a label's seeds (None where undefined)."""
    got = {}
    for f in STAGE_HEAD:
        v = [t[f] for t in tables if t and t.get(f) is not None]
        got[f] = float(np.mean(v)) if v else None
    return got


def stage_lines(s: dict, metrics: dict[str, str]) -> list[str]:
    """Where the error is: per object, the medians of the rotation error, of the translation error across the
    image and in depth, the mean depth bias (> 0: too far), the mean IoU of the predicted visible mask and the
    median coordinate error, on the real split and (after the slash) on held-out renders: real-test's report
    (`s` its summary, `metrics` its {field: name} of the accuracy metrics)."""
    st = s.get("stages") or {}
    if not st:
        return []
    lines = ["", "Errors by stage: medians over the instances (means for the depth bias, > 0 too far, and the mask IoU); "
                 "real photos, then held-out renders after the slash" + (f" ({s['renders']})" if s.get("renders") else
                                                                         " (none: pass --renders)") +
             ". Masks and coordinates are the network's maps on the box's crop; the photos' visible masks are "
             "ray-cast from the annotated objects (unannotated occluders are missed), the renders' read from "
             "mask_visib.", "",
             "| run | object | " + " | ".join(STAGE_HEAD.values()) + " |", "|---|---|" + "---|" * len(STAGE_HEAD)]

    def cell(a, b, f):
        fmt = (lambda x: "-" if x is None else (f"{x:.2f}" if f == "mask_iou" else f"{x:.1f}"))
        return fmt(a.get(f)) + ("" if b is None else f" / {fmt(b.get(f))}")
    for label, got in st.items():
        real, held = got["real"], [t for t in got.get("renders") or [] if t] or None
        objs = list(real[0]["per_object"])
        for o in objs + ["all"]:
            pick = (lambda t: t["overall"]) if o == "all" else (lambda t: t["per_object"].get(o, {}))
            a = _seed_mean([pick(t) for t in real])
            b = _seed_mean([pick(t) for t in held]) if held else None
            name = "all" if o == "all" else f"{o} {s['names'].get(str(o), '')}".strip()
            lines.append(f"| {label} | {name} | " + " | ".join(cell(a, b, f) for f in STAGE_HEAD) + " |")
    held = [(label, [t["table"] for t in got["renders"] if t]) for label, got in st.items()
            if any(got.get("renders") or [])]
    if held:
        lines += ["", "On the held-out renders themselves (mean over seeds): " + "; ".join(
            f"{label} " + ", ".join(f"{name} {np.mean([t[m] for t in ts]):.1f}" for m, name in metrics.items())
            for label, ts in held) + "."]
    return lines
