"""Pose parametrisation of the estimator: allocentric 6D rotation and scale-invariant translation.

Given the box (centre c, size s pixels) a crop is taken around, the network predicts
- the allocentric rotation R_allo = R_view^T R, where R_view turns the optical axis onto the ray
  through the object's projected centre (so a crop's appearance fixes R_allo, wherever it is in the
  image), as the first two columns of the matrix (Zhou et al.'s continuous 6D representation);
- the offset of the projected centre o from the box centre, (o - c) / s;
- the relative depth z_n = t_z s / (f D) (D the object's diameter): an object twice as far has a box
  half the size, so z_n does not change with distance.
"""
from __future__ import annotations

import numpy as np
import torch


def view_rotation(ray: np.ndarray) -> np.ndarray:
    """Rotation taking the optical axis (0, 0, 1) onto the unit ray (3,)."""
    z = np.array([0.0, 0.0, 1.0])
    r = ray / np.linalg.norm(ray)
    v = np.cross(z, r)
    c = float(z @ r)
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3)
    vx = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + vx + vx @ vx * (1.0 / (1.0 + c))


def encode(K: np.ndarray, R: np.ndarray, t: np.ndarray, center: np.ndarray, size: float, diameter: float):
    """(R_allo, offset (2,), z_n) from an egocentric pose and the crop box."""
    o = (K @ t)[:2] / t[2]
    ray = np.linalg.inv(K) @ np.array([o[0], o[1], 1.0])
    R_allo = view_rotation(ray).T @ R
    f = (K[0, 0] + K[1, 1]) / 2
    return R_allo, (o - center) / size, t[2] * size / (f * diameter)


def decode(K: np.ndarray, R_allo: np.ndarray, offset: np.ndarray, z_n: float, center: np.ndarray, size: float,
           diameter: float):
    f = (K[0, 0] + K[1, 1]) / 2
    tz = z_n * f * diameter / size
    o = center + offset * size
    t = tz * (np.linalg.inv(K) @ np.array([o[0], o[1], 1.0]))
    ray = np.linalg.inv(K) @ np.array([o[0], o[1], 1.0])
    return view_rotation(ray) @ R_allo, t


def rot6d_to_matrix(x: torch.Tensor) -> torch.Tensor:
    """(..., 6) -> (..., 3, 3) by Gram-Schmidt on the two predicted columns."""
    a, b = x[..., 0:3], x[..., 3:6]
    c1 = torch.nn.functional.normalize(a, dim=-1)
    b = b - (c1 * b).sum(-1, keepdim=True) * c1
    c2 = torch.nn.functional.normalize(b, dim=-1)
    c3 = torch.cross(c1, c2, dim=-1)
    return torch.stack([c1, c2, c3], dim=-1)


def matrix_to_rot6d(R: np.ndarray) -> np.ndarray:
    return np.concatenate([R[:, 0], R[:, 1]])
