"""How objects rest: the world's up direction in each object's frame, on renders and on real photos.

A pose estimator is only shown the rest orientations its training renders hold. On LM-O's photos every
object stands upright on the table (the table normal in each object's frame is the model's +z within a
few degrees), while free physics drops leave 0 % of six of its objects within 20 degrees of that
(docs/pose-and-study.md, "Real photos: LM-O"). `datagen real-test` reports the cover per object, so a
mismatch is seen before any training.

- Renders know the world: up is the world's +z, given in camera frame by scene_camera.json's
  `cam_R_w2c` (datagen writes it; a BOP split without it has no up to give).
- A real split gives none: per image, the plane through the annotated objects' centres (three or more,
  not on a line) stands for the table, its normal turned toward the camera for up.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from .bop.dataset import BopDataset, open_dataset
from .bop.reader import label_pose
from .errors import DatagenError
from .fileio import read_json
from .ply import read_ply

WITHIN_DEG = 20.0  # a training instance "covers" the real up when its own up lies this close to it
MIN_PLANE_SPREAD_MM = 20.0  # the objects' centres must span a plane: the second-largest extent at least this


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def rendered_ups(dataset: Path | BopDataset, split: str) -> dict[int, np.ndarray]:
    """{obj_id: (N, 3) unit vectors}: the world's up in the object's frame for every instance of a split
    whose images carry cam_R_w2c (an empty dict where none does). `dataset`: a folder or a BopDataset."""
    out: dict[int, list] = {}
    ds = open_dataset(dataset)
    for sd in ds.scenes(split):
        gt, cams = ds.gt(sd), ds.camera(sd)
        for k, insts in gt.items():
            cam = cams.get(k) or {}
            if "cam_R_w2c" not in cam:
                continue
            up_cam = np.asarray(cam["cam_R_w2c"], float).reshape(3, 3) @ np.array([0.0, 0.0, 1.0])
            for n, inst in enumerate(insts):
                R, _ = label_pose(inst, f"{sd / 'scene_gt.json'}: image {k} instance {n}")
                out.setdefault(int(inst["obj_id"]), []).append(R.T @ up_cam)
    return {o: _unit(np.array(v)) for o, v in out.items()}


def table_up(ts: np.ndarray) -> np.ndarray | None:
    """The normal (camera frame, toward the camera) of the plane through object centres `ts` (N, 3; mm), or
    None when fewer than three centres or they lie on a line."""
    if len(ts) < 3:
        return None
    c = ts.mean(axis=0)
    _, s, vt = np.linalg.svd(ts - c)
    if s[1] / np.sqrt(len(ts)) < MIN_PLANE_SPREAD_MM / 2:
        return None
    n = vt[2]
    return -n if n @ (-c) < 0 else n  # the camera (the origin) is above the table


def support_up(poses: list[tuple[np.ndarray, np.ndarray]], vertices: list[np.ndarray | None],
               rounds: int = 3) -> np.ndarray | None:
    """The table's normal under objects at `poses` (camera frame): first the plane through their centres, then
    (models given) through each one's lowest point along that normal, which is where a resting object touches
    the table; centres alone tilt the plane by the objects' differing heights."""
    ts = np.array([t for _, t in poses])
    up = table_up(ts)
    for _ in range(rounds if up is not None and all(v is not None for v in vertices) else 0):
        contacts = [R @ v[np.argmin(v @ (R.T @ up))] + t for (R, t), v in zip(poses, vertices)]
        refit = table_up(np.array(contacts))
        if refit is None:
            break
        up = refit
    return up


def model_vertices(models_dir: Path, info: dict | None = None) -> dict[int, np.ndarray]:
    """{obj_id: vertices (mm)} of a BOP models folder, for `real_ups`' contact points (`info`: its
    models_info.json, where a caller has it)."""
    info = read_json(Path(models_dir) / "models_info.json") if info is None else info
    return {int(o): read_ply(Path(models_dir) / f"obj_{int(o):06d}.ply").vertices for o in info}


def real_ups(split_dir: Path, models: dict[int, np.ndarray] | None = None,
             dataset: BopDataset | None = None) -> dict[int, np.ndarray]:
    """{obj_id: (N, 3) unit vectors}: each image's table normal in the frame of each object it annotates
    (`models`: {obj_id: model vertices, mm}, for the contact points; without, the centres' plane).
    `dataset`: the handle a command has open on the split's dataset."""
    out: dict[int, list] = {}
    models = models or {}
    split_dir = Path(split_dir)
    ds = dataset if dataset is not None else open_dataset(split_dir.parent)
    for sd in ds.scenes(split_dir.name):
        gt = ds.gt(sd)
        for k, insts in gt.items():
            poses = [label_pose(inst, f"{sd / 'scene_gt.json'}: image {k} instance {n}") for n, inst in enumerate(insts)]
            up = support_up(poses, [models.get(int(i["obj_id"])) for i in insts]) if poses else None
            if up is None:
                continue
            for inst, (R, _) in zip(insts, poses):
                out.setdefault(int(inst["obj_id"]), []).append(R.T @ up)
    return {o: _unit(np.array(v)) for o, v in out.items()}


def _angles_deg(vs: np.ndarray, d: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(vs @ d, -1.0, 1.0)))


def coverage(train: dict[int, np.ndarray], real: dict[int, np.ndarray]) -> dict[str, dict]:
    """Per object of the real split: its mean up (object frame), the spread about it (median angle,
    degrees), and the share of training instances whose up lies within WITHIN_DEG of it (None where the
    training set has no instance of the object or no up)."""
    got = {}
    for o in sorted(real):
        raw = real[o].mean(axis=0)
        mean = _unit(raw) if np.linalg.norm(raw) > 1e-6 else real[o][0]  # ups that cancel: no mean, the first
        tr = train.get(o)
        share = None if tr is None or not len(tr) else float(100.0 * np.mean(_angles_deg(tr, mean) <= WITHIN_DEG))
        got[str(o)] = {"real_up": [round(float(x), 4) for x in mean], "real_instances": int(len(real[o])),
                       "real_spread_deg": round(float(np.median(_angles_deg(real[o], mean))), 2),
                       "train_instances": 0 if tr is None else int(len(tr)),
                       "train_share_within_deg": None if share is None else round(share, 1)}
    return got


PRIOR_FIX = ("a rest_prior.json is what `datagen real-test` writes: {\"objects\": {\"<obj_id>\": {\"up\": [x, y, z], "
             "\"spread_deg\": s}}}, the up direction in the object's frame")


def read_rest_prior(path: str) -> dict[int, tuple[np.ndarray, float]]:
    """{obj_id: (unit up in the object's frame, spread in degrees)} of a rest_prior.json, checked (read once
    per process and version of the file: every scene of a render asks)."""
    p = Path(path)
    return _read_rest_prior(str(p), p.stat().st_mtime_ns if p.is_file() else 0)


@functools.cache
def _read_rest_prior(path: str, _mtime: int) -> dict[int, tuple[np.ndarray, float]]:
    body = read_json(path, "physics.rest_prior")
    try:
        got = {}
        for o, v in body["objects"].items():
            up, spread = np.array(v["up"], float), float(v["spread_deg"])
            if up.shape != (3,) or not np.isfinite(up).all() or np.linalg.norm(up) < 1e-6 or not 0 <= spread <= 90:
                raise ValueError(o)
            got[int(o)] = (up / np.linalg.norm(up), spread)
        return got
    except (KeyError, TypeError, ValueError, AttributeError):
        raise DatagenError(f"{path}: not a rest prior ({PRIOR_FIX}; spread_deg in 0..90)") from None


def rest_prior_body(cov: dict[str, dict], source: str) -> dict:
    """What `datagen real-test` writes as rest_prior.json from a real split's cover (`coverage`)."""
    return {"source": source, "within_deg": WITHIN_DEG,
            "objects": {o: {"up": c["real_up"], "spread_deg": c["real_spread_deg"], "instances": c["real_instances"]}
                        for o, c in cov.items() if c["real_spread_deg"] <= 90},  # two opposite rests: no one up
            "left_out": sorted(o for o, c in cov.items() if c["real_spread_deg"] > 90)}


def prior_rotation(rng: np.random.Generator, up: np.ndarray, spread_deg: float) -> np.ndarray:
    """A world-from-object rotation whose world +z is, in the object's frame, `up` moved by a random tangent
    offset (per axis sigma = spread / 1.177: a median angle of `spread_deg`), turned at random about +z."""
    e1 = np.cross(up, [1.0, 0.0, 0.0] if abs(up[0]) < 0.9 else [0.0, 1.0, 0.0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    a, b = rng.normal(0.0, np.radians(spread_deg) / 1.1774, 2)
    d = up + a * e1 + b * e2
    d /= np.linalg.norm(d)
    align, _ = Rotation.align_vectors([[0.0, 0.0, 1.0]], [d])  # object frame -> world: d to +z
    return (Rotation.from_euler("z", rng.uniform(0.0, 2 * np.pi)) * align).as_matrix()
