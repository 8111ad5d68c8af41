"""The two-pass scheme of the paper and the alternatives it is compared with.

- paper: inpaint with M4, then inpaint that result with M8 (as written).
- ring:  inpaint with M4, then re-fill only the ring M8 \\ M4 of that result, keeping pass 1 inside
         M4 as known pixels. Backends that ignore the hole's content make `paper` equal to a
         single M8 pass; `ring` is a second pass that can still use pass 1.
- feather: pass 1 with M4; in the ring, a blend of the paper's pass 2 and the pass-1 image whose
           weight falls linearly from 1 at the M4 edge to 0 at the M8 edge (halo removed near the
           marker, original pixels kept further out).
- 4x, 8x: single passes, for comparison.
A remover (the learned backend) has no passes: it gets M0, M4 and M8 at once and `mode` does not apply.
"""
from __future__ import annotations

import cv2
import numpy as np

from .backends import MarkerMasks, is_remover

MODES = ("paper", "ring", "feather", "4x", "8x")
REMOVER_MODE = "joint"  # what the records say for a remover: one pass over M0, M4 and M8 together


def run_passes(img: np.ndarray, m4: np.ndarray, m8: np.ndarray, backend, mode: str = "paper",
               m0: np.ndarray | None = None, regions: np.ndarray | None = None, albedo=None):
    """Returns (pass1, final); for single-pass modes and removers pass1 is the final image. `regions`:
    the visible objects' label map a remover may use, `albedo` the targets' model albedo (None: not known)."""
    if is_remover(backend):
        if m0 is None:
            raise ValueError("a remover needs M0")
        out = backend.remove(img, MarkerMasks(m0, m4, m8, regions, albedo))
        return out, out
    if mode == "4x":
        out = backend(img, m4)
        return out, out
    if mode == "8x":
        out = backend(img, m8)
        return out, out
    p1 = backend(img, m4)
    if mode == "paper":
        return p1, backend(p1, m8)
    if mode == "ring":
        return p1, backend(p1, m8 & ~m4)
    if mode == "feather":
        return p1, feather(p1, backend(p1, m8), m4, m8)
    raise ValueError(f"unknown mode {mode}")


def feather(p1: np.ndarray, p2: np.ndarray, m4: np.ndarray, m8: np.ndarray) -> np.ndarray:
    """p1 inside M4; in M8 minus M4, p2 weighted 1 at the M4 edge down to 0 at the M8 edge."""
    d_in = cv2.distanceTransform((~m4).astype(np.uint8), cv2.DIST_L2, 3)   # distance to M4
    d_out = cv2.distanceTransform(m8.astype(np.uint8), cv2.DIST_L2, 3)    # distance to outside M8
    w = np.where(m8 & ~m4, d_out / np.maximum(d_in + d_out, 1e-6), 0.0)[..., None]
    out = p1.astype(np.float64) * (1 - w) + p2.astype(np.float64) * w
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)
