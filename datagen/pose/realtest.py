"""Testing the study's models on a user's real BOP test split (the paper's YCB-V tables).

A real dataset numbers its objects its own way (YCB-V's sugar box is 3, ours may be 2) and keeps
its images as it likes (jpg, per-image K, depth scales). The models were trained on our ids, so the
real split is seen through a view: a folder with our models, the real split's labels renumbered to
our ids (instances of other objects left out) and its image folders linked, not copied. Objects are
matched by name (a names.json beside the models, as ours) or else by geometry (diameter and extents
within 1 %: the same mesh). Boxes come from the real scene_gt_info.json: an oracle detector, as in the
markerless tables.
"""
from __future__ import annotations

import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from ..bop.reader import camera_K, find_image, label_pose, list_scenes
from ..bop.writer import targets_file
from ..errors import DatagenError
from ..fileio import read_json, write_json_atomic, write_record_json
from ..guard import file_digest, fingerprint, read_record, record_path, replace_dir
from .data import box_of

GEOMETRY_TOL = 0.01


def parse_spec(spec: str, flag: str = "--real-test") -> tuple[Path, str]:
    """DIR[:SPLIT] -> (root, split); the split defaults to test. `flag`: the option it came from."""
    head, sep, tail = spec.rpartition(":")
    root, split = (Path(head), tail) if sep and head and tail and "/" not in tail else (Path(spec), "test")
    if not (root / split).is_dir():
        raise DatagenError(f"{flag} {spec}: no split folder {root / split} (write DIR[:SPLIT], e.g. "
                           f"/data/ycbv:test, with DIR a BOP dataset root holding models/ and the split)")
    return root, split


def _info(models_dir: Path) -> dict[int, dict]:
    info = read_json(models_dir / "models_info.json", "models_info")
    try:
        return {int(k): v for k, v in info.items()}
    except (ValueError, AttributeError):
        raise DatagenError(f"{models_dir / 'models_info.json'}: keys must be object ids") from None


def _geometry(v: dict) -> np.ndarray:
    return np.array([v["diameter"], *sorted((v["size_x"], v["size_y"], v["size_z"]))], float)


def match_objects(ours: Path, real: Path, wanted: set[int] | None = None, mine: dict | None = None) -> dict[int, int]:
    """{real obj_id: our obj_id} for the objects both models folders hold (ours limited to `wanted`; `mine`: our
    models_info.json as a caller's dataset handle already parsed it)."""
    mine = _info(ours) if mine is None else {int(k): v for k, v in mine.items()}
    theirs = _info(real)
    if wanted is not None:
        mine = {o: v for o, v in mine.items() if o in wanted}
    n_mine, n_theirs = ours / "names.json", real / "names.json"
    if n_mine.is_file() and n_theirs.is_file():
        a, b = read_json(n_mine), read_json(n_theirs)
        got = {int(b[n]): int(a[n]) for n in a if n in b and int(a[n]) in mine}
    else:
        got = {}
        for o, v in mine.items():
            try:
                g = _geometry(v)
                near = [r for r, w in theirs.items()
                        if np.all(np.abs(_geometry(w) - g) <= GEOMETRY_TOL * g[0])]
            except (KeyError, TypeError, ValueError):
                raise DatagenError(f"{real / 'models_info.json'}: diameter and size_x/y/z are needed to "
                                   f"match objects by geometry (or put a names.json beside the models)") from None
            if len(near) > 1:
                raise DatagenError(f"{real}: objects {near} all match our object {o} in size; put a "
                                   f"names.json ({{\"name\": obj_id}}) beside the models to say which is which")
            if near:
                got[near[0]] = o
    if not got:
        ours_d = {o: round(v["diameter"], 1) for o, v in mine.items()}
        theirs_d = {o: round(v.get("diameter", 0), 1) for o, v in theirs.items()}
        raise DatagenError(f"{real / 'models_info.json'}: none of its objects is one the study trained on "
                           f"(our diameters {ours_d}, theirs {theirs_d}); the study's recipe must use the real "
                           f"dataset's models: set objects.models_dir to {real} and name the targets by id")
    return got


VIEW_VERSION = 2  # 2: every label, camera and image of the real split checked as the view is built


def _obj_id(g, where: str) -> int:
    try:
        return int(g["obj_id"])
    except (KeyError, TypeError, ValueError):
        raise DatagenError(f"{where}: needs an integer obj_id; fix or drop the label") from None


def _check_image(sd: Path, k: str, gt_file: Path) -> tuple[int, int]:
    """The image's size, from its pixels: a missing or undecodable image is named in the user's split."""
    img = find_image(sd, "rgb", int(k))
    if img is None:
        raise DatagenError(f"{sd / 'rgb'}: image {int(k):06d} missing, but {gt_file} labels it; add the image or "
                           f"drop its labels")
    pix = cv2.imread(str(img), cv2.IMREAD_UNCHANGED)
    if pix is None or pix.ndim < 2 or min(pix.shape[:2]) < 1:
        raise DatagenError(f"{img}: not a readable image (truncated, empty or of another format); replace it or "
                           f"drop its labels from {gt_file}")
    return pix.shape[1], pix.shape[0]


def _view_files(view: Path) -> dict[str, str]:
    """Every entry under the view (links not followed): its sha256, or 'link' / 'dir'."""
    got = {}
    for dirpath, dirs, files in os.walk(view):
        d = Path(dirpath)
        for n in dirs + files:
            q = d / n
            rel = q.relative_to(view).as_posix()
            got[rel] = "link" if q.is_symlink() else "dir" if q.is_dir() else file_digest(q)
    return got


def build_view(ours: Path, real: Path, split: str, view: Path) -> dict:
    """The real split renumbered to our ids, at `view` (rebuilt when the real labels or our models
    change). Every label, camera and image it keeps is checked here, against the user's own files, so
    a later error never names the view's copy. Returns {"matched": {real: ours}, "images": n, "instances": n}."""
    return view_of(ours, real, split, view)[0]


def view_of(ours: Path, real: Path, split: str, view: Path, ours_ds=None) -> tuple[dict, str]:
    """`build_view`, returning also the view's inputs (the digest its record keeps); `ours_ds`: a handle open
    on `ours` (its models_info.json read once)."""
    mapping = match_objects(ours / "models", real / "models", mine=None if ours_ds is None else ours_ds.models_info())
    inputs = fingerprint(real / split, real / "models", ours / "models")
    rec = read_record(view)
    if (rec and rec.get("inputs") == inputs and rec.get("version") == VIEW_VERSION and view.is_dir()
            and rec.get("files") == _view_files(view)):
        return rec["summary"], inputs
    tmp = view.parent / f".{view.name}.tmp_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    try:  # a refused split leaves nothing behind
        shutil.copytree(ours / "models", tmp / "models")
        if (real / "camera.json").is_file():
            shutil.copy2(real / "camera.json", tmp / "camera.json")
        n_img = n_inst = 0
        for sd in list_scenes(real / split):
            files = {f: sd / f for f in ("scene_gt.json", "scene_gt_info.json", "scene_camera.json")}
            gt, info, cams = (read_json(f) for f in files.values())
            for f, body in zip(files.values(), (gt, info, cams)):
                if not isinstance(body, dict) or not all(isinstance(k, str) and k.isdigit() for k in body):
                    raise DatagenError(f"{f}: must be an object keyed by image id (\"0\", \"1\", ...)")
            new_gt, new_info, new_cams = {}, {}, {}
            for k in sorted(gt, key=int):
                if (not isinstance(gt[k], list) or not isinstance(info.get(k), list) or len(info[k]) != len(gt[k])
                        or k not in cams):
                    raise DatagenError(f"{sd}: image {k}: scene_gt.json, scene_gt_info.json and scene_camera.json "
                                       f"disagree (every labelled image needs an info entry per instance and a camera)")
                where = f"{files['scene_gt.json']}: image {k}"
                keep = [(n, g, i) for n, (g, i) in enumerate(zip(gt[k], info[k]))
                        if _obj_id(g, f"{where} instance {n}") in mapping]
                if keep:
                    size = _check_image(sd, k, files["scene_gt.json"])
                    camera_K(cams, k, files["scene_camera.json"], size)
                    for n, g, i in keep:
                        label_pose(g, f"{where} instance {n}")
                        box_of(i, f"{files['scene_gt_info.json']}: image {k} instance {n}")
                    new_gt[k] = [dict(g, obj_id=mapping[int(g["obj_id"])]) for _, g, _ in keep]
                    new_info[k] = [i for _, _, i in keep]
                    new_cams[k] = cams[k]
                    n_img, n_inst = n_img + 1, n_inst + len(keep)
            if not new_gt:
                continue
            out = tmp / split / sd.name
            out.mkdir(parents=True)
            for name, body in (("scene_gt.json", new_gt), ("scene_gt_info.json", new_info),
                               ("scene_camera.json", new_cams)):
                write_json_atomic(out / name, body)
            for folder in ("rgb", "depth"):  # linked, never copied or modified: they are the user's
                if (sd / folder).is_dir():
                    os.symlink((sd / folder).resolve(), out / folder, target_is_directory=True)
        if not n_inst:
            raise DatagenError(f"{real / split}: no labelled instance of the matched objects {sorted(mapping)}")
        tf = targets_file(real, split)
        if tf.is_file():
            targets = [dict(t, obj_id=mapping[int(t["obj_id"])]) for t in read_json(tf) if int(t["obj_id"]) in mapping]
            write_json_atomic(targets_file(tmp, split), targets)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    summary = {"matched": {str(r): o for r, o in sorted(mapping.items())}, "images": n_img, "instances": n_inst}
    files = _view_files(tmp)  # the same entries once moved
    # while the view is replaced its record says so: a kill in between leaves a view this command owns
    write_json_atomic(record_path(view), {"stage": "real-test view", "version": VIEW_VERSION, "pending": True})
    replace_dir(tmp, view)
    write_record_json(record_path(view), {"stage": "real-test view", "version": VIEW_VERSION, "inputs": inputs,
                                          "summary": summary, "files": files})
    return summary, inputs
