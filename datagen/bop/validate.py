"""`datagen validate`: checks any BOP dataset (ours or downloaded) and names every problem.

Each problem is reported as `file: id: what is wrong`; the exit status is 1 when there is any.
"""
from __future__ import annotations

import json
import re
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import trimesh
from PIL import Image

from ..labels import bbox_xywh
from ..errors import DatagenError
from ..fileio import JSON_MAX_BYTES, check_size
from ..geometry import intrinsics_problem, pinhole_problem, rotation_problem
from ..guard import content_changes
from ..ply import PLY_MAX_BYTES, mesh_problem
from .reader import find_image, list_splits
from .writer import targets_file

if TYPE_CHECKING:
    from .dataset import BopDataset

PLY_TYPES = {"char", "uchar", "short", "ushort", "int", "uint", "float", "double"}
MASK_NAME = re.compile(r"^(\d{6})_(\d{6})\.png$")


class Report:
    def __init__(self):
        self.problems: list[str] = []
        self.checked = {"splits": 0, "scenes": 0, "images": 0, "instances": 0, "models": 0}
        self.sizes: dict[tuple[int, int], list[Path]] = {}     # (width, height) -> the per-image files of it

    def add(self, where, msg):
        self.problems.append(f"{where}: {msg}")

    @property
    def ok(self) -> bool:
        return not self.problems


def _load_json(path: Path, rep: Report, dataset: BopDataset | None = None):
    """The parsed file, or None with its problem in `rep`; a parsed label or dataset file is handed to
    `dataset` (a command's BopDataset handle), so the stage that validated its input reads none again."""
    if not path.is_file():
        rep.add(path, "missing")
        return None
    if dataset is not None:
        have, parsed = dataset.parsed(path)
        if have:  # read (with the same size limit) by an earlier step of this command
            return parsed
    try:
        check_size(path, JSON_MAX_BYTES, "BOP label file")
        parsed = json.loads(path.read_text())
        if dataset is not None:
            dataset.known(path, parsed)
        return parsed
    except json.JSONDecodeError as e:
        rep.add(path, f"invalid JSON (line {e.lineno}: {e.msg})")
    except DatagenError as e:
        rep.add(path, str(e).removeprefix(f"{path}: "))
    except (OSError, UnicodeDecodeError) as e:
        rep.add(path, f"unreadable ({e})")
    return None


def _floats(v, n) -> bool:
    return isinstance(v, list) and len(v) == n and all(isinstance(x, (int, float)) and np.isfinite(x) for x in v)


def ply_header(path: Path) -> tuple[list[str], int]:
    with open(path, "rb") as f:  # the header only: a model may be large
        head = f.read(8192).split(b"end_header")[0].decode("latin-1")
    types = []
    for line in head.splitlines():
        p = line.split()
        if p[:1] == ["property"]:
            types += p[2:4] if p[1] == "list" else [p[1]]
    return types, head.count("element vertex")


def check_models(root: Path, rep: Report, dataset: BopDataset | None = None) -> dict:
    mdir = root / "models"
    info = _load_json(mdir / "models_info.json", rep, dataset)
    if not isinstance(info, dict):
        return {}
    models = {}
    for key, entry in info.items():
        where = f"{mdir / 'models_info.json'}: obj {key}"
        if not key.isdigit() or key != str(int(key)):
            rep.add(where, "keys must be unpadded integer strings")
            continue
        ply = mdir / f"obj_{int(key):06d}.ply"
        if not ply.is_file():
            rep.add(ply, "missing (listed in models_info.json)")
            continue
        rep.checked["models"] += 1
        try:
            check_size(ply, PLY_MAX_BYTES, "object model (PLY)")
        except DatagenError as e:
            rep.add(ply, str(e).removeprefix(f"{ply}: "))
            continue
        types, _ = ply_header(ply)
        bad = sorted(set(types) - PLY_TYPES)
        if bad:
            rep.add(ply, f"PLY type names {bad}; the BOP toolkit accepts {sorted(PLY_TYPES)} (write 'float', not 'float32')")
            continue
        try:
            tm = trimesh.load(ply, process=False, force="mesh")
        except Exception as e:
            rep.add(ply, f"unreadable PLY ({e})")
            continue
        problem = mesh_problem(tm)
        if problem:
            rep.add(ply, problem)
            continue
        v = np.asarray(tm.vertices, float)
        lo, hi = v.min(0), v.max(0)
        hull = np.asarray(tm.convex_hull.vertices) if len(v) > 4 else v
        diam = float(np.sqrt(((hull[:, None] - hull[None]) ** 2).sum(-1)).max())
        for name in ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z"):
            if not isinstance(entry.get(name), (int, float)):
                rep.add(where, f"field '{name}' missing or not a number")
        if isinstance(entry.get("diameter"), (int, float)) and abs(entry["diameter"] - diam) > max(0.5, 0.01 * diam):
            rep.add(where, f"diameter {entry['diameter']:.2f} but the PLY gives {diam:.2f} mm")
        for ax, i in (("x", 0), ("y", 1), ("z", 2)):
            mn, sz = entry.get(f"min_{ax}"), entry.get(f"size_{ax}")
            if isinstance(mn, (int, float)) and abs(mn - lo[i]) > 0.5:
                rep.add(where, f"min_{ax} {mn:.2f} but the PLY gives {lo[i]:.2f} mm")
            if isinstance(sz, (int, float)) and abs(sz - (hi[i] - lo[i])) > 0.5:
                rep.add(where, f"size_{ax} {sz:.2f} but the PLY gives {hi[i] - lo[i]:.2f} mm")
        models[int(key)] = (v, float(entry.get("diameter", diam)))
    return models


PER_INSTANCE = ("mask", "mask_visib")
PER_IMAGE_NAME = re.compile(r"^\d{6}\.(png|jpg|jpeg|tif)$", re.IGNORECASE)


def decode_image(path: Path) -> np.ndarray | None:
    """The pixels of an image file, fully decoded (a truncated file fails here, not in training)."""
    try:
        with Image.open(path) as im:
            im.load()
            return np.asarray(im)
    except (OSError, ValueError, SyntaxError):
        return None


def image_folders(sd: Path) -> list[str]:
    """Every per-image folder of a scene (rgb, the marker twins, depth, marker masks, inpainted images...):
    a folder holding files named {im_id:06d}.ext, besides the per-instance mask/ and mask_visib/."""
    return sorted(p.name for p in sd.iterdir() if p.is_dir() and not p.name.startswith(".")
                  and p.name not in PER_INSTANCE and any(PER_IMAGE_NAME.match(q.name) for q in p.iterdir()))


def _check_image(sd: Path, folder: str, im: int, W, H, rep: Report) -> np.ndarray | None:
    """Decode one image of a per-image folder and check its size and type by what the folder holds."""
    path = find_image(sd, folder, im)
    if path is None:
        rep.add(sd / folder, f"image {im:06d} missing")
        return None
    a = decode_image(path)
    if a is None:
        rep.add(path, "unreadable or truncated image")
        return None
    rep.sizes.setdefault((a.shape[1], a.shape[0]), []).append(path)
    if a.shape[:2] != (H, W):
        rep.add(path, f"size {a.shape[1]}x{a.shape[0]} but camera.json says {W}x{H}")
        return None
    if folder.startswith("depth") or (folder.startswith("mask") and folder.endswith("_id")):
        if a.dtype != np.uint16 or a.ndim != 2:
            rep.add(path, f"must be a single-channel uint16 PNG (got {a.dtype}, shape {a.shape})")
            return None
    elif folder.startswith("mask"):
        if a.dtype != np.uint8 or a.ndim != 2 or not np.isin(a, (0, 255)).all():
            rep.add(path, "must be a single-channel uint8 PNG with values 0 and 255")
            return None
    elif a.dtype != np.uint8 or a.ndim not in (2, 3):
        rep.add(path, f"must be an 8-bit grey or colour image (got {a.dtype}, shape {a.shape})")
        return None
    return a


def pose_problems(R: np.ndarray, t: np.ndarray, diam: float) -> list[str]:
    """What is wrong with one pose label (a rotation that is none, a translation in metres)."""
    out = []
    problem = rotation_problem(R)
    if problem:
        out.append(f"cam_R_m2c {problem}")
    # in metres the whole vector is small; an object beside the lens (z near 0, x or y far out of view,
    # as a shell camera among a dense pile meets one) is as near the camera plane as a mm label gets
    if 0 < np.linalg.norm(t) < max(10.0, 0.2 * diam):
        out.append(f"cam_t_m2c {t.round(4).tolist()} is implausibly close for an object of diameter "
                   f"{diam:.0f} mm: translations look like metres (BOP uses mm)")
    return out


NOISE_FILE = "scene_gt_noise.json"  # `datagen perturb`'s record of the noise it added to each label


def _label_noise(noise, k: str, g: int) -> np.ndarray:
    """The translation noise `datagen perturb` recorded for an instance (zero for unperturbed labels)."""
    try:
        e = noise[k][g]
        return np.array(e.get("dt_from_source_mm", e["dt_mm"]), float).reshape(3)
    except (KeyError, IndexError, TypeError, ValueError):
        return np.zeros(3)


def check_content(root: Path, rep: Report) -> None:
    for path, msg in content_changes(root):
        rep.add(path, msg)


def check_scene(sd: Path, cam: dict, models: dict, rep: Report, rgb: str = "rgb",
                dataset: BopDataset | None = None) -> None:
    """`dataset`: a BopDataset handle, given what was parsed here so later stages need not read it again."""
    W, H = cam.get("width"), cam.get("height")
    check_content(sd, rep)
    noise = _load_json(sd / NOISE_FILE, rep, dataset) if (sd / NOISE_FILE).is_file() else None
    gt = _load_json(sd / "scene_gt.json", rep, dataset)
    cams = _load_json(sd / "scene_camera.json", rep, dataset)
    info = _load_json(sd / "scene_gt_info.json", rep, dataset)
    if not isinstance(gt, dict) or not isinstance(cams, dict):
        return
    for f, d in (("scene_gt.json", gt), ("scene_camera.json", cams), ("scene_gt_info.json", info or {})):
        for k in d:
            if not k.isdigit() or k != str(int(k)):
                rep.add(sd / f, f"image key '{k}' must be an unpadded integer string")
    for k in sorted(set(cams) - set(gt), key=lambda x: int(x) if x.isdigit() else -1):
        rep.add(sd / "scene_gt.json", f"image {k}: missing (it is in scene_camera.json)")
    for k in sorted(set(gt) - set(cams), key=lambda x: int(x) if x.isdigit() else -1):
        rep.add(sd / "scene_camera.json", f"image {k}: missing (it is in scene_gt.json)")
    if info is not None:
        for k in sorted(set(gt) ^ set(info)):
            rep.add(sd / "scene_gt_info.json", f"image {k}: present in only one of scene_gt / scene_gt_info")
    expected_masks = {"mask": set(), "mask_visib": set()}
    folders = image_folders(sd)
    for k in sorted((set(gt) & set(cams)), key=lambda x: int(x) if x.isdigit() else -1):
        if not k.isdigit():
            continue
        im = int(k)
        rep.checked["images"] += 1
        c = cams[k]
        where_c = f"{sd / 'scene_camera.json'}: image {k}"
        if not _floats(c.get("cam_K"), 9):
            rep.add(where_c, "cam_K must be 9 numbers")
            continue
        Kc = np.array(c["cam_K"], float).reshape(3, 3)
        size = (W, H) if isinstance(W, int) and isinstance(H, int) else (None, None)
        problem = pinhole_problem(Kc) or intrinsics_problem(Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2], *size)
        if problem:
            rep.add(where_c, f"cam_K {problem}")
            continue
        ds = c.get("depth_scale", cam.get("depth_scale"))
        if not isinstance(ds, (int, float)) or ds <= 0:
            rep.add(where_c, f"depth_scale {ds!r} must be a positive number")
            ds = None
        if find_image(sd, rgb, im) is None and rgb not in folders:
            rep.add(sd / rgb, f"image {im:06d} missing")
        decoded = {f: _check_image(sd, f, im, W, H, rep) for f in folders}
        depth, dpath = decoded.get("depth"), find_image(sd, "depth", im)
        insts = gt[k]
        if not isinstance(insts, list):
            rep.add(f"{sd / 'scene_gt.json'}: image {k}", "must be a list of instances")
            continue
        infos = info.get(k) if isinstance(info, dict) else None
        if infos is not None and len(infos) != len(insts):
            rep.add(f"{sd / 'scene_gt_info.json'}: image {k}", f"{len(infos)} entries for {len(insts)} instances")
            infos = None
        for g, inst in enumerate(insts):
            rep.checked["instances"] += 1
            where = f"{sd / 'scene_gt.json'}: image {k} instance {g}"
            if not (_floats(inst.get("cam_R_m2c"), 9) and _floats(inst.get("cam_t_m2c"), 3)
                    and isinstance(inst.get("obj_id"), int)):
                rep.add(where, "needs cam_R_m2c (9 numbers), cam_t_m2c (3 numbers, mm) and obj_id (int)")
                continue
            R = np.array(inst["cam_R_m2c"]).reshape(3, 3)
            t = np.array(inst["cam_t_m2c"], float)
            oid = inst["obj_id"]
            if models and oid not in models:
                rep.add(where, f"obj_id {oid} is not in models/models_info.json")
            diam = models[oid][1] if oid in models else 100.0
            for msg in pose_problems(R, t, diam):
                rep.add(where, msg)
            t = t - _label_noise(noise, k, g)  # depth shows the true pose, not a perturbed label
            for folder in ("mask", "mask_visib"):
                expected_masks[folder].add(f"{im:06d}_{g:06d}.png")
            mpath, vpath = sd / "mask" / f"{im:06d}_{g:06d}.png", sd / "mask_visib" / f"{im:06d}_{g:06d}.png"
            masks = {}
            for name, p in (("mask", mpath), ("mask_visib", vpath)):
                if not p.is_file():
                    rep.add(p, "missing")
                    continue
                m = decode_image(p)
                if m is None or m.ndim != 2 or m.dtype != np.uint8 or m.shape != (H, W):
                    rep.add(p, f"mask must be a {W}x{H} single-channel uint8 PNG")
                    continue
                if not np.isin(m, (0, 255)).all():
                    rep.add(p, "mask values must be 0 or 255")
                masks[name] = m > 0
            if len(masks) == 2 and (masks["mask_visib"] & ~masks["mask"]).any():
                rep.add(vpath, f"{int((masks['mask_visib'] & ~masks['mask']).sum())} px lie outside mask/")
            if infos is not None and "mask_visib" in masks:
                inf = infos[g]
                wi = f"{sd / 'scene_gt_info.json'}: image {k} instance {g}"
                n_visib = int(masks["mask_visib"].sum())
                if inf.get("px_count_visib") != n_visib:
                    rep.add(wi, f"px_count_visib {inf.get('px_count_visib')} but mask_visib has {n_visib} px")
                # as the toolkit's calc_gt_info: px_count_all counts the whole silhouette, beyond the image too
                n_all = int(masks["mask"].sum()) if "mask" in masks else None
                all_ = inf.get("px_count_all")
                if n_all is not None and (not isinstance(all_, int) or all_ < n_all):
                    rep.add(wi, f"px_count_all {all_} but mask has {n_all} px inside the image alone")
                if inf.get("bbox_visib") != bbox_xywh(masks["mask_visib"]):
                    rep.add(wi, f"bbox_visib {inf.get('bbox_visib')} but mask_visib gives "
                                f"{bbox_xywh(masks['mask_visib'])} ([x_min, y_min, x_max - x_min, y_max - y_min], "
                                f"as the BOP toolkit computes it)")
                if n_all is not None and all_ == n_all and n_visib > 0 and inf.get("bbox_obj") != bbox_xywh(masks["mask"]):
                    rep.add(wi, f"bbox_obj {inf.get('bbox_obj')} but mask gives {bbox_xywh(masks['mask'])}")
                if isinstance(all_, int) and all_ > 0 and abs(inf.get("visib_fract", -1) - n_visib / all_) > 1e-6:
                    rep.add(wi, f"visib_fract {inf.get('visib_fract')} but px_count_visib / px_count_all is "
                                f"{n_visib / all_:.6f}")
            # depth must agree with the pose: the visible surface lies within a diameter of the centre
            if depth is not None and ds and "mask_visib" in masks and masks["mask_visib"].sum() >= 20 and t[2] > 0:
                z = depth[masks["mask_visib"]].astype(float) * ds
                z = z[z > 0]
                if len(z) >= 20 and abs(np.median(z) - t[2]) > diam:
                    rep.add(dpath, f"instance {g}: depth inside mask_visib is {np.median(z):.0f} mm but the object "
                                   f"is at z = {t[2]:.0f} mm (diameter {diam:.0f} mm): wrong depth_scale ({ds})?")
    for folder, names in expected_masks.items():
        d = sd / folder
        if d.is_dir():
            for p in sorted(d.iterdir()):
                if p.name not in names:
                    why = "not named {im_id:06d}_{gt_id:06d}.png" if not MASK_NAME.match(p.name) else \
                        "names no instance of scene_gt.json"
                    rep.add(p, f"unexpected mask file ({why})")


def validate(root: str | Path, splits: list[str] | None = None, dataset: BopDataset | None = None) -> Report:
    """`dataset`: the BopDataset handle of root a command has open: its scene listing is used, and it keeps
    the label files read here (a stage that validates its input first then reads none of them again)."""
    root = Path(root)
    rep = Report()
    check_content(root, rep)
    cam = _load_json(root / "camera.json", rep, dataset) or {}
    if not isinstance(cam, dict):
        rep.add(root / "camera.json", "must be a JSON object with fx, fy, cx, cy, width, height, depth_scale")
        cam = {}
    bad = [key for key in ("fx", "fy", "cx", "cy", "width", "height", "depth_scale")
           if not isinstance(cam.get(key), (int, float)) or isinstance(cam.get(key), bool)]
    for key in bad:
        rep.add(root / "camera.json", f"field '{key}' missing or not a number")
    if not bad:
        problem = intrinsics_problem(cam["fx"], cam["fy"], cam["cx"], cam["cy"], cam["width"], cam["height"])
        if problem:
            rep.add(root / "camera.json", problem)
    models = check_models(root, rep, dataset)
    if splits is None:
        splits = list_splits(root)
    if not splits:
        rep.add(root, "no split folder with scene folders (e.g. train_pbr/000000/)")
    for split in splits:
        sdir = root / split
        if not sdir.is_dir():
            rep.add(sdir, "split folder missing")
            continue
        rep.checked["splits"] += 1
        scenes = dataset.scenes(split) if dataset is not None else \
            sorted(p for p in sdir.iterdir() if p.is_dir() and p.name.isdigit())
        for sd in scenes:
            rep.checked["scenes"] += 1
            check_scene(sd, cam, models, rep, dataset=dataset)
        if split.startswith("test"):
            tfile = targets_file(root, split)
            targets = _load_json(tfile, rep, dataset)
            if isinstance(targets, list):
                for i, t in enumerate(targets):
                    if not all(isinstance(t.get(k), int) for k in ("scene_id", "im_id", "obj_id", "inst_count")):
                        rep.add(tfile, f"entry {i}: needs integer scene_id, im_id, obj_id, inst_count")
                    elif not (sdir / f"{t['scene_id']:06d}").is_dir():
                        rep.add(tfile, f"entry {i}: scene {t['scene_id']} not in {split}/")
    if len(rep.sizes) > 1:
        rep.problems.insert(0, mixed_sizes(root, rep.sizes, cam))
    return rep


def mixed_sizes(root: Path, sizes: dict[tuple[int, int], list[Path]], cam: dict) -> str:
    """One line for a dataset whose images have different sizes: which sizes, where, and what to do."""
    listed = ", ".join(f"{w}x{h} ({len(ps)} file(s), e.g. {ps[0]})"
                       for (w, h), ps in sorted(sizes.items(), key=lambda kv: -len(kv[1]))[:4])
    more = f" and {len(sizes) - 4} more sizes" if len(sizes) > 4 else ""
    return (f"{root}: images of this dataset have {len(sizes)} different sizes: {listed}{more}; camera.json says "
            f"{cam.get('width')}x{cam.get('height')}. A BOP dataset has one image size (camera.json width, "
            f"height). For a COLMAP capture, rerun `datagen capture` with --new-camera common (the default "
            f"when the model's cameras differ): one pinhole camera for all images, each resampled to it; "
            f"otherwise resample every image to one size and scale cam_K in scene_camera.json to match")


def require_valid(root: str | Path, splits: list[str] | None = None, why: str = "",
                  dataset: BopDataset | None = None) -> None:
    """Refuse to build on a dataset that does not validate, naming the first problems (`dataset`: as for
    `validate`)."""
    rep = validate(root, splits, dataset)
    if not rep.ok:
        shown = "\n  ".join(rep.problems[:8])
        more = f"\n  ... and {len(rep.problems) - 8} more" if len(rep.problems) > 8 else ""
        raise DatagenError(f"{root}: the dataset does not validate ({len(rep.problems)} problem(s)){why}:\n  {shown}"
                           f"{more}\nfix or re-create these files (`datagen validate {root}` lists them all)")
