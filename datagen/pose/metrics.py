"""Pose error metrics: ADD, ADD-S, ADD-(S), recall at k x diameter, the PoseCNN AUC, R/t errors.

AUC, exactly: with errors e_i in metres for all n instances (a missing prediction is an infinite
error) and T = 0.1 m, the accuracy curve is the right-continuous step function
acc(tau) = #{i : e_i <= tau} / n, and

    AUC = (1 / T) * integral_0^T acc(tau) dtau = (1 / (n T)) * sum over e_i < T of (T - e_i),

computed in closed form (no sampling of thresholds). PoseCNN's VOCap evaluates the same curve at
the right end of each step, which adds max(e_i < T) / (n T) at most.
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

AUC_MAX_M = 0.1


def model_points(mesh: trimesh.Trimesh, n: int = 1000, seed: int = 0) -> np.ndarray:
    """Evenly spread surface points (Poisson-disk style rejection sampling), padded by area sampling."""
    pts, _ = trimesh.sample.sample_surface_even(mesh, n, seed=seed)
    if len(pts) < n:
        extra, _ = trimesh.sample.sample_surface(mesh, n - len(pts), seed=seed + 1)
        pts = np.concatenate([pts, extra])
    return np.asarray(pts[:n], float)


def _posed(R, t, pts):
    return pts @ np.asarray(R, float).reshape(3, 3).T + np.asarray(t, float).reshape(1, 3)


def add(R_e, t_e, R_g, t_g, pts) -> float:
    return float(np.linalg.norm(_posed(R_e, t_e, pts) - _posed(R_g, t_g, pts), axis=1).mean())


def adds(R_e, t_e, R_g, t_g, pts) -> float:
    """Mean distance from each GT-posed point to the nearest estimate-posed point (KD-tree)."""
    d, _ = cKDTree(_posed(R_e, t_e, pts)).query(_posed(R_g, t_g, pts), k=1)
    return float(d.mean())


def add_or_adds(R_e, t_e, R_g, t_g, pts, symmetric: bool) -> float:
    return adds(R_e, t_e, R_g, t_g, pts) if symmetric else add(R_e, t_e, R_g, t_g, pts)


def rotation_error_deg(R_e, R_g) -> float:
    Rr = np.asarray(R_e, float).reshape(3, 3).T @ np.asarray(R_g, float).reshape(3, 3)
    return float(np.degrees(Rotation.from_matrix(Rr).magnitude()))


def symmetric_rotation_error_deg(R_e, R_g, syms: np.ndarray) -> float:
    """The smallest angle between R_e and R_g S over the object's symmetry rotations S (identity first)."""
    M = np.asarray(R_e, float).reshape(3, 3).T @ np.asarray(R_g, float).reshape(3, 3)
    tr = np.einsum("ij,sji->s", M, syms)  # trace(M S)
    return float(np.degrees(np.arccos(np.clip((tr.max() - 1) / 2, -1.0, 1.0))))


def translation_error_mm(t_e, t_g) -> float:
    return float(np.linalg.norm(np.asarray(t_e, float) - np.asarray(t_g, float)))


def recall(errors_mm, diameters_mm, k: float = 0.1) -> float:
    """Fraction of instances with error strictly below k x diameter (misses: inf)."""
    e = np.asarray(errors_mm, float)
    return float(np.mean(e < k * np.asarray(diameters_mm, float))) if len(e) else 0.0


def auc(errors_mm, max_m: float = AUC_MAX_M) -> float:
    """PoseCNN-style area under the accuracy-threshold curve on [0, max_m], normalised to 1."""
    e = np.asarray(errors_mm, float) / 1000.0
    if len(e) == 0:
        return 0.0
    hit = e[e < max_m]
    return float(np.sum(max_m - hit) / (len(e) * max_m))


def is_symmetric(info: dict) -> bool:
    return bool(info.get("symmetries_discrete") or info.get("symmetries_continuous"))


def symmetry_rotations(info: dict, n_continuous: int = 36) -> np.ndarray:
    """Rotations of the object's symmetry group (identity first), sampling continuous ones: every product of
    a continuous and a discrete one, as the BOP toolkit's get_symmetry_transformations (an object with both,
    a cylinder that also flips, has the flipped turns too)."""
    disc = [np.eye(3)] + [np.array(s, float).reshape(4, 4)[:3, :3] for s in info.get("symmetries_discrete", [])]
    cont = [np.eye(3)]
    for c in info.get("symmetries_continuous", []):
        ax = np.array(c["axis"], float)
        ax /= np.linalg.norm(ax)
        for k in range(1, n_continuous):
            cont.append(Rotation.from_rotvec(ax * 2 * np.pi * k / n_continuous).as_matrix())
    return np.array([C @ D for C in cont for D in disc])
