"""Appearance augmentation of training crops, of the kinds GDR-Net and ZebraPose train with
(colour jitter, blur, sensor noise, coarse dropout). Geometry is never touched here: labels stay
exact. Deterministic given the generator."""
from __future__ import annotations

import cv2
import numpy as np


def augment(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """x: float32 (S, S, 3) in [0, 1] -> augmented copy."""
    x = x.copy()
    if rng.random() < 0.8:  # colour: brightness, contrast, saturation, per-channel gain
        grey = x.mean(axis=2, keepdims=True)
        x = grey + (x - grey) * rng.uniform(0.5, 1.5)
        x = (x - x.mean()) * rng.uniform(0.7, 1.3) + x.mean()
        x = x * rng.uniform(0.7, 1.3) * rng.uniform(0.9, 1.1, 3) + rng.uniform(-0.08, 0.08)
    if rng.random() < 0.3:  # blur (defocus / motion-free Gaussian)
        sigma = rng.uniform(0.3, 1.2)
        x = cv2.GaussianBlur(x, (0, 0), sigma)
    if rng.random() < 0.5:  # sensor noise
        x = x + rng.normal(0, rng.uniform(0.005, 0.04), x.shape)
    if rng.random() < 0.3:  # coarse dropout: a few rectangles of flat colour (unlabelled occluders)
        S = x.shape[0]
        for _ in range(int(rng.integers(1, 4))):
            w, h = (rng.uniform(0.1, 0.3, 2) * S).astype(int)
            x0, y0 = rng.integers(0, S - w), rng.integers(0, S - h)
            x[y0:y0 + h, x0:x0 + w] = rng.uniform(0, 1, 3)
    return np.clip(x, 0, 1).astype(np.float32)
