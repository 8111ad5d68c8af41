"""Turning render passes into BOP labels: masks, boxes, pixel counts, depth PNGs (plain numpy)."""
from __future__ import annotations

import numpy as np

from .geometry import project


def bbox_xywh(mask: np.ndarray) -> list[int]:
    """Tight box of a boolean mask as the BOP toolkit computes it (misc.calc_2d_bbox):
    [x_min, y_min, x_max - x_min, y_max - y_min]; [-1, -1, -1, -1] for an empty mask."""
    ys, xs = np.nonzero(mask)
    return box_of(xs, ys)


def box_of(xs: np.ndarray, ys: np.ndarray) -> list[int]:
    if len(xs) == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def bbox_projected(K, R, t, vertices: np.ndarray) -> list[int]:
    """Pixel box [x, y, w, h] (w, h in pixels covered) of the projected model, not clipped to the
    image: what silhouette renders are grouped by."""
    uv = project(K, R, t, vertices)
    x0, y0 = np.floor(uv.min(0)).astype(int)
    x1, y1 = np.floor(uv.max(0)).astype(int)
    return [int(x0), int(y0), int(x1 - x0 + 1), int(y1 - y0 + 1)]


def amodal_canvas(width: int, height: int) -> tuple[int, int, int, int]:
    """The canvas the BOP toolkit's calc_gt_info renders the whole silhouette on: three times the
    image, centred on it (inclusive x0, y0, x1, y1 in image pixel coordinates)."""
    return -width, -height, 2 * width - 1, 2 * height - 1


def gt_info(mask_full: np.ndarray, mask_visib: np.ndarray, depth_mm: np.ndarray,
            outside: tuple[np.ndarray, np.ndarray] = (np.zeros(0, int), np.zeros(0, int))) -> dict:
    """scene_gt_info entry exactly as the toolkit's calc_gt_info computes it: the whole silhouette is
    `mask_full` plus the pixels `outside` (xs, ys) the image on the toolkit's canvas; the boxes are
    [-1, -1, -1, -1] when no pixel is visible."""
    ys, xs = np.nonzero(mask_full)
    px_all = int(len(xs) + len(outside[0]))
    px_visib = int(mask_visib.sum())
    visible = px_visib > 0
    return {
        "bbox_obj": box_of(np.concatenate([xs, outside[0]]), np.concatenate([ys, outside[1]])) if visible
        else [-1, -1, -1, -1],
        "bbox_visib": bbox_xywh(mask_visib),
        "px_count_all": px_all,
        "px_count_valid": int((mask_full & (depth_mm > 0)).sum()),
        "px_count_visib": px_visib,
        "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
    }


def depth_to_png(depth_mm: np.ndarray, depth_scale: float) -> np.ndarray:
    """uint16 depth image: value x depth_scale = mm; 0 where unknown or out of range."""
    d = np.rint(depth_mm / depth_scale)
    d[(depth_mm <= 0) | (d > 65535)] = 0
    return d.astype(np.uint16)


def group_non_overlapping(boxes: dict[str, list[int]]) -> list[list[str]]:
    """Greedy groups of names whose boxes do not overlap (one silhouette render per group)."""
    groups: list[list[str]] = []
    for name, b in boxes.items():
        for g in groups:
            if all(not _overlap(b, boxes[o]) for o in g):
                g.append(name)
                break
        else:
            groups.append([name])
    return groups


def _overlap(a, b, pad: int = 2) -> bool:
    return not (a[0] + a[2] + pad <= b[0] or b[0] + b[2] + pad <= a[0] or a[1] + a[3] + pad <= b[1]
                or b[1] + b[3] + pad <= a[1])
