"""What the inpainting backends and the marker removers share: the masks a remover is handed
(`MarkerMasks`) and the boxes around the parts of a hole that both work on (`mask_crops`).

Below both `backends.py` (the registry, which builds a learned remover on demand) and `learned.py`
(the remover), so neither imports the other for these; both names are importable from
`backends.py` too, as before.
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class MarkerMasks:
    """What a remover gets besides the image: the projected markers M0 and the dilations M4, M8 (bool),
    and where known the markerless scene's visible objects as a label map (`regions`, 0: none) and the
    targets' model albedo near the markers (`albedo`: sRGB map and where it is known, `albedo.albedo_map`)."""
    m0: np.ndarray
    m4: np.ndarray
    m8: np.ndarray
    regions: np.ndarray | None = None
    albedo: tuple[np.ndarray, np.ndarray] | None = None


def mask_crops(hole: np.ndarray, margin: int):
    """Boxes (y0, y1, x0, x1) around connected parts of the hole, merged when they overlap."""
    n, _, st, _ = cv2.connectedComponentsWithStats(hole.astype(np.uint8), connectivity=8)
    H, W = hole.shape
    boxes = []
    for i in range(1, n):
        x, y, w, h = st[i, :4]
        boxes.append([max(0, y - margin), min(H, y + h + margin), max(0, x - margin), min(W, x + w + margin)])
    merged = True
    while merged:
        merged = False
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                a, b = boxes[i], boxes[j]
                if a[0] < b[1] and b[0] < a[1] and a[2] < b[3] and b[2] < a[3]:
                    boxes[i] = [min(a[0], b[0]), max(a[1], b[1]), min(a[2], b[2]), max(a[3], b[3])]
                    boxes.pop(j)
                    merged = True
                    break
            if merged:
                break
    return boxes
