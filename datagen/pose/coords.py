"""Dense object-coordinate targets of the GDR estimator, from the ray caster the GDR-Net export uses.

Each training instance's silhouette is cast once (datagen.raycast, occluders ignored: the full,
amodal surface, as GDR-Net's xyz maps) and kept on disk under a key of the model file, K, R, t and
image size, so variants that share labels (I-V) share one cache. Coordinates are normalised by
the model's box from models_info.json into [0, 1]^3.

Symmetric objects: the label is replaced by its closest symmetric equivalent, the one whose
allocentric rotation is nearest the identity, so that one appearance always has one target.
"""
from __future__ import annotations

import hashlib
import io
from pathlib import Path

import cv2
import numpy as np

from ..bop.dataset import BopDataset, open_dataset
from ..errors import DatagenError
from ..fileio import write_bytes_atomic
from ..ply import read_ply
from ..raycast import cast_object
from .geometry import view_rotation


def symmetry_transforms(info: dict, n_continuous: int = 36) -> np.ndarray:
    """(S, 4, 4) symmetry transforms of models_info.json (identity first), continuous ones sampled."""
    from scipy.spatial.transform import Rotation
    out = [np.eye(4)]
    for s in info.get("symmetries_discrete", []):
        out.append(np.array(s, float).reshape(4, 4))
    for c in info.get("symmetries_continuous", []):
        ax = np.array(c["axis"], float)
        ax /= np.linalg.norm(ax)
        off = np.array(c.get("offset", [0, 0, 0]), float)
        for k in range(1, n_continuous):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(ax * 2 * np.pi * k / n_continuous).as_matrix()
            T[:3, 3] = off - T[:3, :3] @ off
            out.append(T)
    return np.array(out)


def closest_symmetric(K: np.ndarray, R: np.ndarray, t: np.ndarray, syms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The symmetric equivalent (R S_R, R S_t + t) of a pose whose allocentric rotation is nearest the
    identity (the same object surface in the camera, so the same image)."""
    if len(syms) == 1:
        return R, t
    o = K @ t
    Rv = view_rotation(np.linalg.inv(K) @ np.array([o[0] / o[2], o[1] / o[2], 1.0]))
    best, arg = -np.inf, 0
    for i, S in enumerate(syms):
        tr = np.trace(Rv.T @ R @ S[:3, :3])  # cos(angle to identity) grows with the trace
        if tr > best + 1e-9:
            best, arg = tr, i
    S = syms[arg]
    return R @ S[:3, :3], R @ S[:3, 3] + t


class ObjectModel:
    """A model's mesh, box (normalisation) and symmetries, checked once."""

    def __init__(self, dataset: Path, obj_id: int, info: dict):
        path = Path(dataset) / "models" / f"obj_{obj_id:06d}.ply"
        if not path.is_file():
            raise DatagenError(f"{path}: model missing; the GDR estimator needs every object's mesh")
        self.path = path
        self.mesh = read_ply(path).trimesh()
        try:
            self.lo = np.array([info["min_x"], info["min_y"], info["min_z"]], float)
            self.size = np.array([info["size_x"], info["size_y"], info["size_z"]], float)
        except KeyError as e:
            raise DatagenError(f"{dataset / 'models' / 'models_info.json'}: object {obj_id} lacks {e}; write the "
                               f"model box (min_x.., size_x..) as BOP does (`datagen` writes it)") from None
        if len(self.mesh.faces) == 0 or not np.all(self.size > 1e-6) or self.mesh.area <= 0:
            raise DatagenError(f"{path}: degenerate mesh ({len(self.mesh.faces)} faces, box size {self.size.tolist()} "
                               f"mm): no object coordinates are possible; give the object a closed surface with "
                               f"extent in x, y and z")
        self.syms = symmetry_transforms(info)
        self.digest = hashlib.sha256(path.read_bytes()).hexdigest()[:16]
        self._regions = None

    def regions(self, n: int) -> np.ndarray:
        """(n, 3) normalised centres of GDR-Net's surface regions: farthest-point samples of the surface
        (deterministic); a pixel's region is the centre nearest its model coordinate."""
        if self._regions is None or len(self._regions) != n:
            from ..export.surface import farthest_points
            from .metrics import model_points
            self._regions = self.normalise(farthest_points(model_points(self.mesh, 2000, seed=0), n))
        return self._regions

    def normalise(self, pts_mm: np.ndarray) -> np.ndarray:
        return ((pts_mm - self.lo) / self.size).astype(np.float32)

    def denormalise(self, xyz: np.ndarray) -> np.ndarray:
        return xyz.astype(float) * self.size + self.lo


def load_models(dataset: Path | BopDataset, obj_ids: list[int]) -> dict[int, ObjectModel]:
    """`dataset`: a folder, or the BopDataset handle a command has open on it (models_info.json read once)."""
    ds = open_dataset(dataset)
    info_path = ds.root / "models" / "models_info.json"
    if not ds.has_file("models/models_info.json"):
        raise DatagenError(f"{info_path}: not found; the GDR estimator needs the dataset's models")
    info = {int(k): v for k, v in ds.models_info().items()}
    missing = [o for o in obj_ids if o not in info]
    if missing:
        raise DatagenError(f"{info_path}: objects {missing} of the labels are not listed")
    return {o: ObjectModel(ds.root, o, info[o]) for o in obj_ids}


class Targets:
    """Per-instance target patch: normalised coordinates over the silhouette's box (+1 px), with the
    silhouette; `x0, y0` is the patch's top-left pixel in the image."""

    __slots__ = ("x0", "y0", "xyz", "mask")

    def __init__(self, x0: int, y0: int, xyz: np.ndarray, mask: np.ndarray):
        self.x0, self.y0, self.xyz, self.mask = x0, y0, xyz, mask


class CoordCache:
    """Targets cast once per instance, kept in memory and (when `folder` is given) on disk."""

    def __init__(self, models: dict[int, ObjectModel], folder: Path | None = None):
        self.models, self.folder, self.mem = models, Path(folder) if folder else None, {}
        if self.folder:
            self.folder.mkdir(parents=True, exist_ok=True)

    def key(self, obj_id, K, R, t, shape) -> str:
        h = hashlib.sha256(self.models[obj_id].digest.encode())
        for a in (K, R, t):
            h.update(np.round(np.asarray(a, float), 9).tobytes())
        h.update(np.asarray(shape, np.int64).tobytes())
        return h.hexdigest()[:24]

    def get(self, obj_id: int, K, R, t, shape: tuple[int, int]) -> Targets:
        k = self.key(obj_id, K, R, t, shape)
        hit = self.mem.get(k)
        if hit is not None:
            return hit
        ys = xs = pts = None
        path = self.folder / f"{k}.npz" if self.folder else None
        if path is not None and path.is_file():
            try:
                with np.load(path) as z:
                    ys, xs, pts = z["ys"], z["xs"], z["xyz"]
            except (OSError, ValueError, KeyError):
                ys = None  # a damaged cache file is cast again
        if ys is None:
            m = self.models[obj_id]
            Rs, ts = closest_symmetric(np.asarray(K, float), np.asarray(R, float), np.asarray(t, float), m.syms)
            hits = cast_object(m.mesh, K, Rs, ts, shape)
            ys, xs, pts = hits.ys.astype(np.int32), hits.xs.astype(np.int32), m.normalise(hits.points)
            if path is not None:
                buf = io.BytesIO()
                np.savez(buf, ys=ys, xs=xs, xyz=pts)
                write_bytes_atomic(path, buf.getvalue())
        out = _patch(ys, xs, pts)
        self.mem[k] = out
        return out


def _patch(ys, xs, pts) -> Targets:
    if len(xs) == 0:
        return Targets(0, 0, np.zeros((1, 1, 3), np.float32), np.zeros((1, 1), np.float32))
    x0, y0 = int(xs.min()) - 1, int(ys.min()) - 1
    h, w = int(ys.max()) - y0 + 2, int(xs.max()) - x0 + 2
    xyz = np.zeros((h, w, 3), np.float32)
    mask = np.zeros((h, w), np.float32)
    xyz[ys - y0, xs - x0] = pts
    mask[ys - y0, xs - x0] = 1.0
    return Targets(x0, y0, xyz, mask)


def region_labels(xyz: np.ndarray, mask: np.ndarray, centres: np.ndarray) -> np.ndarray:
    """(M, M) region index (0..n-1) of each silhouette pixel of a (3, M, M) map, -1 elsewhere."""
    lab = np.full(mask.shape, -1, np.int64)
    sel = mask > 0
    if sel.any():
        p = xyz[:, sel].T  # (N, 3)
        # nearest centre: argmin |p - c|^2 = argmin (|c|^2 - 2 p.c)
        lab[sel] = ((centres ** 2).sum(1)[None] - 2.0 * p @ centres.T).argmin(1)
    return lab


def patch_affine(tg: Targets, A: np.ndarray) -> np.ndarray:
    """The image->crop affine A (2x3) for pixels of the patch aligned to `tg` (its top-left at x0, y0)."""
    Ap = A.copy()
    Ap[:, 2] = A[:, 2] + A[:, :2] @ np.array([tg.x0, tg.y0], float)
    return Ap


def warp_silhouette(tg: Targets, A: np.ndarray, out: int) -> np.ndarray:
    """The silhouette alone under the image->crop affine A, linearly interpolated (a soft edge): where
    a crop's background is replaced."""
    return cv2.warpAffine(tg.mask.astype(np.float32), patch_affine(tg, A), (out, out), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def warp_targets(tg: Targets, A: np.ndarray, out: int) -> tuple[np.ndarray, np.ndarray]:
    """The targets under the image->map affine A (2x3): (3, out, out) coordinates and (out, out)
    silhouette. Inside the silhouette coordinates are interpolated linearly; at its edge, where the
    linear value would mix in the background, the nearest pixel's value is taken."""
    Ap = patch_affine(tg, A)
    kw = dict(dsize=(out, out), borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    lin = cv2.warpAffine(tg.xyz, Ap, flags=cv2.INTER_LINEAR, **kw)
    near = cv2.warpAffine(tg.xyz, Ap, flags=cv2.INTER_NEAREST, **kw)
    mlin = cv2.warpAffine(tg.mask, Ap, flags=cv2.INTER_LINEAR, **kw)
    mnear = cv2.warpAffine(tg.mask, Ap, flags=cv2.INTER_NEAREST, **kw)
    xyz = np.where((mlin > 0.999)[..., None], lin, near) * mnear[..., None]
    return xyz.transpose(2, 0, 1).astype(np.float32), mnear.astype(np.float32)
