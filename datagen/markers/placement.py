"""Random marker placement (the paper's marker augmentation), done right.

Points are sampled area-weighted on the host surface; the sphere centre is pushed out along the
surface normal by the radius. A candidate is rejected when the sphere would overlap another
marker, dig into its host elsewhere, penetrate another object (its convex hull, which is also
its collision shape) or the floor. Tries are bounded; fewer markers than asked is reported.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from ..geometry import invert_pose, transform


@dataclass
class Obstacle:
    """Another object in the scene: its convex hull in model frame and its world pose (mm)."""
    hull: trimesh.Trimesh
    T_world: np.ndarray
    radius: float  # bounding sphere radius about the model origin

    @staticmethod
    def from_mesh(tm: trimesh.Trimesh, T_world) -> "Obstacle":
        hull = tm.convex_hull
        return Obstacle(hull, np.asarray(T_world, float), float(np.linalg.norm(tm.vertices, axis=1).max()))


def sphere_is_free(center_w: np.ndarray, radius: float, gap: float, obstacles: list[Obstacle],
                   floor_z: float = 0.0) -> bool:
    """True when a sphere at `center_w` (mm, world) keeps `gap` from the floor and all obstacles."""
    if center_w[2] - radius < floor_z + gap:
        return False
    for ob in obstacles:
        c = ob.T_world[:3, 3]
        if np.linalg.norm(center_w - c) > ob.radius + radius + gap:
            continue
        p = transform(invert_pose(ob.T_world), center_w[None])
        # trimesh: positive inside, negative outside
        if ob.hull.nearest.signed_distance(p)[0] > -(radius + gap):
            return False
    return True


def sample_markers_on_host(host: trimesh.Trimesh, T_world_host: np.ndarray, count: int, radius: float, gap: float,
                           obstacles: list[Obstacle], placed_world: list[np.ndarray], rng: np.random.Generator,
                           max_tries: int, floor_z: float = 0.0) -> np.ndarray:
    """Up to `count` marker centres (model frame, mm) on `host`; `placed_world` is extended in place."""
    T = np.asarray(T_world_host, float)
    out = []
    tries = 0
    batch = 64
    while len(out) < count and tries < max_tries:
        pts, fidx = trimesh.sample.sample_surface(host, batch, seed=int(rng.integers(2**31)))
        centers = pts + radius * host.face_normals[fidx]
        for c in centers:
            if len(out) >= count or tries >= max_tries:
                break
            tries += 1
            cw = transform(T, c[None])[0]
            if any(np.linalg.norm(cw - q) < 2 * radius + gap for q in placed_world):
                continue
            # the sphere touches its host at the sampled point; it must not reach it anywhere else
            _, d, _ = trimesh.proximity.closest_point(host, c[None])
            if d[0] < radius * (1 - 1e-3):
                continue
            if not sphere_is_free(cw, radius, gap, obstacles, floor_z):
                continue
            out.append(c)
            placed_world.append(cw)
    return np.array(out).reshape(-1, 3)
