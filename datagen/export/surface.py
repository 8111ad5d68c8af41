"""Dense surface points of a model, farthest-point samples, and ZebraPose's hierarchical surface codes.

ZebraPose labels each surface point with a 16-bit code: the vertices of an upsampled mesh are split
into two equal halves by 2-means, each half again, 16 times (2^16 classes); the first split is the
most significant bit. A pixel's class is the class of the coded vertex nearest to its surface point,
and `Class_CorresPoint` holds each class's mean point (mm) for the 2D-3D correspondences at test.
"""
from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial import cKDTree

FPS_COUNTS = (4, 8, 12, 16, 20, 32, 64, 128, 256)  # the fps{N}_and_center keys GDR-Net configs use


def dense_vertices(tm: trimesh.Trimesh, min_count: int) -> tuple[np.ndarray, np.ndarray]:
    """Vertices and faces of the mesh subdivided until it has at least `min_count` vertices
    (edges shortened evenly, so the vertices cover the surface at a near-uniform density)."""
    v, f = np.asarray(tm.vertices, float), np.asarray(tm.faces, np.int64)
    area = float(tm.area)
    # start above the edge length of an even mesh with min_count vertices (~2 equilateral faces each)
    edge = 3.0 * np.sqrt(4.0 * area / (np.sqrt(3.0) * 2.0 * max(min_count, 1)))
    while True:
        vv, ff = trimesh.remesh.subdivide_to_size(v, f, max_edge=edge, max_iter=20)
        vv, inverse = np.unique(np.round(vv, 9), axis=0, return_inverse=True)
        if len(vv) >= min_count:
            return vv, inverse.reshape(-1)[ff]
        edge *= 0.9


def farthest_points(points: np.ndarray, n: int) -> np.ndarray:
    """Greedy farthest-point sampling, starting from the point farthest from the centroid
    (deterministic: no random start)."""
    points = np.asarray(points, float)
    n = min(n, len(points))
    first = int(np.argmax(np.linalg.norm(points - points.mean(0), axis=1)))
    chosen = [first]
    dist = np.linalg.norm(points - points[first], axis=1)
    for _ in range(1, n):
        i = int(np.argmax(dist))
        chosen.append(i)
        dist = np.minimum(dist, np.linalg.norm(points - points[i], axis=1))
    return points[chosen]


def fps_entry(surface_pts: np.ndarray, vertices: np.ndarray, counts) -> dict:
    """GDR-Net's fps_points.pkl entry of one object: `fps{N}_and_center` -> (N+1, 3) metres, the last
    row the mean of the model vertices. Samples come from the dense surface points, not the raw
    vertices, so a box with 8 corners still gets 64 spread points."""
    centre = np.asarray(vertices, float).mean(0) / 1000.0
    most = farthest_points(surface_pts, max(counts)) / 1000.0
    # greedy FPS is prefix-consistent: the first N of a longer run are the N-point result
    return {f"fps{n}_and_center": np.concatenate([most[:n], centre[None]]).astype(np.float32) for n in counts}


def surface_codes(points: np.ndarray, bits: int = 16, iters: int = 10) -> np.ndarray:
    """Class id (0 .. 2^bits - 1) of every point: `bits` levels of balanced 2-means splits.

    Every group of a level is split at once (a batched Lloyd iteration over padded groups; scipy's
    k-means runs one group per call, 65535 calls for 16 bits). Centres start at the point farthest
    from the group mean and the point farthest from that (deterministic). The points are then ranked
    by how much closer they are to centre 0 than to centre 1 and cut at the middle, so halves are equal
    (ZebraPose balances its splits too) and every class is non-empty when len(points) >= 2^bits.
    """
    points = np.asarray(points, float)
    n = len(points)
    if n < 2 ** bits:
        raise ValueError(f"{n} points cannot fill {2 ** bits} classes")
    ids = np.zeros(n, np.int64)
    order = np.arange(n)  # points sorted so that each group is a contiguous run
    bounds = np.array([0, n])
    for level in range(bits):
        G = len(bounds) - 1
        sizes = np.diff(bounds)
        S = int(sizes.max())
        slot = np.arange(S)[None, :]
        valid = slot < sizes[:, None]                                   # (G, S)
        idx = np.where(valid, bounds[:-1, None] + slot, bounds[:-1, None])
        P = points[order[idx]]                                          # (G, S, 3), padding repeats a member
        w = valid[..., None].astype(float)
        mean = (P * w).sum(1) / sizes[:, None]
        far0 = np.argmax(np.where(valid, np.linalg.norm(P - mean[:, None], axis=2), -1), axis=1)
        c0 = P[np.arange(G), far0]
        far1 = np.argmax(np.where(valid, np.linalg.norm(P - c0[:, None], axis=2), -1), axis=1)
        c1 = P[np.arange(G), far1]
        for _ in range(iters):
            d0 = np.linalg.norm(P - c0[:, None], axis=2)
            d1 = np.linalg.norm(P - c1[:, None], axis=2)
            a = ((d0 <= d1) & valid)[..., None]
            b = ((d0 > d1) & valid)[..., None]
            na, nb = a.sum(1), b.sum(1)
            c0 = np.where(na > 0, (P * a).sum(1) / np.maximum(na, 1), c0)
            c1 = np.where(nb > 0, (P * b).sum(1) / np.maximum(nb, 1), c1)
        score = np.linalg.norm(P - c0[:, None], axis=2) - np.linalg.norm(P - c1[:, None], axis=2)
        score = np.where(valid, score, np.inf)
        rank = np.argsort(score, axis=1, kind="stable")                 # valid slots first
        new_order = order.copy()
        lows = sizes - sizes // 2
        for_g = np.repeat(np.arange(G), sizes)
        pos = _ranges(sizes)
        new_order[bounds[:-1][for_g] + pos] = order[idx[for_g, rank[for_g, pos]]]
        order = new_order
        high = pos >= lows[for_g]
        ids[order[high]] += 1 << (bits - 1 - level)
        bounds = np.sort(np.concatenate([bounds, bounds[:-1] + lows]))
    return ids


def _ranges(sizes: np.ndarray) -> np.ndarray:
    """concatenate([arange(s) for s in sizes]) without the Python loop."""
    starts = np.repeat(np.cumsum(sizes) - sizes, sizes)
    return np.arange(int(sizes.sum())) - starts


def class_centres(points: np.ndarray, ids: np.ndarray, bits: int = 16) -> np.ndarray:
    """Mean point (mm) of each class: ZebraPose's Class_CorresPoint table."""
    n = 2 ** bits
    sums = np.zeros((n, 3))
    np.add.at(sums, ids, points)
    counts = np.bincount(ids, minlength=n).astype(float)
    return sums / np.maximum(counts, 1)[:, None]


class CodedModel:
    """A model's coded vertices with a KD-tree, to label surface points by their nearest vertex."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, ids: np.ndarray, bits: int = 16):
        self.vertices, self.faces, self.ids, self.bits = vertices, faces, ids, bits
        self.tree = cKDTree(vertices)
        self.centres = class_centres(vertices, ids, bits)

    def classify(self, pts_mm: np.ndarray) -> np.ndarray:
        if len(pts_mm) == 0:
            return np.zeros(0, np.int64)
        _, i = self.tree.query(pts_mm)
        return self.ids[i]


def code_image(shape: tuple[int, int], ys: np.ndarray, xs: np.ndarray, ids: np.ndarray) -> np.ndarray:
    """ZebraPose's label image in OpenCV channel order (B, G, R): R = id & 0xFF, G = id >> 8 & 0xFF,
    B = id >> 16; background 0. Write it with cv2.imwrite as is."""
    img = np.zeros((*shape, 3), np.uint8)
    img[ys, xs, 2] = ids & 0xFF
    img[ys, xs, 1] = (ids >> 8) & 0xFF
    img[ys, xs, 0] = (ids >> 16) & 0xFF
    return img

