"""GDR-Net's per-instance object-coordinate maps from the ray-cast silhouette (datagen.raycast):
the full, amodal silhouette their xyz maps cover, clipped at the image border."""
from __future__ import annotations

import numpy as np

from ..raycast import Hits


def xyz_crop(hits: Hits, shape: tuple[int, int]) -> dict:
    """GDR-Net's xyz record: float16 model coordinates in metres over the inclusive box `xyxy`,
    0 outside the silhouette; an object with no pixel gets a zero image over the whole frame."""
    H, W = shape
    box = hits.xyxy()
    if box is None:
        return {"xyz_crop": np.zeros((H, W, 3), np.float16), "xyxy": [0, 0, W - 1, H - 1]}
    x1, y1, x2, y2 = box
    crop = np.zeros((y2 - y1 + 1, x2 - x1 + 1, 3), np.float32)
    crop[hits.ys - y1, hits.xs - x1] = hits.points / 1000.0
    return {"xyz_crop": crop.astype(np.float16), "xyxy": box}
