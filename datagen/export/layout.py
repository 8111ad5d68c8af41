"""Write a dataset folder laid out for GDR-Net, GDRNPP or ZebraPose, with their training targets.

What each trainer reads (from their loaders; see ../shared/DESIGN.md and docs/export-and-trainers.md):
- all: BOP files, object ids contiguous from 1, `models/` and `models_eval/` (mm), `camera.json`,
  test splits with png rgb, full GT, masks, `test_targets_bop19.json` at the root;
- GDR-Net / GDRNPP: train rgb as `.jpg` (their PBR loaders hard-code it),
  `train_pbr/xyz_crop/{scene}/{im}_{inst}-xyz.pkl` and `models/fps_points.pkl`;
- ZebraPose: `train_pbr_GT/{scene}/{im}_{inst}.png` surface-code images and
  `models_GT_color/Class_CorresPoint{obj}.txt` (+ the coded mesh).
Files equal to the source's are hardlinks. The export is built in a temporary folder beside OUT,
scene by scene (a rerun resumes), and renamed to OUT when complete and valid.
"""
from __future__ import annotations

import logging
import pickle
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
from tqdm import tqdm

from ..bop.dataset import BopDataset, open_dataset
from ..bop.reader import camera_K, find_image, label_pose
from ..bop.validate import require_valid, validate
from ..bop.writer import targets_file
from ..errors import DatagenError
from ..fileio import read_image, read_json, write_bytes_atomic, write_image_atomic, write_json_atomic
from ..guard import check_out, output_lock, write_content_record
from ..links import disk_usage, link_or_copy, link_tree
from ..ply import MeshData, read_ply, write_ply
from ..raycast import cast_object
from .coords import xyz_crop
from .surface import FPS_COUNTS, CodedModel, code_image, dense_vertices, fps_entry, surface_codes

log = logging.getLogger(__name__)
TRAINERS = ("gdrnet", "gdrnpp", "zebrapose")
RESERVED = {"lm", "lmo", "ycbv", "tless", "tudl", "hb", "icbin", "itodd", "hope", "ruapc", "icmi", "tyol"}
CODE_BITS = 16  # ZebraPose's default: divide_number_each_itration = 2, number_of_itration = 16
EXPORT_VERSION = 1


def dataset_name(src: Path, name: str | None) -> str:
    """A BOP dataset name: lowercase letters and digits only ('_' and '-' break BOP result-file parsing)."""
    if name is None:
        name = "dg" + re.sub(r"[^a-z0-9]", "", src.resolve().name.lower().replace(".", "p"))
    if not re.fullmatch(r"[a-z][a-z0-9]*", name):
        raise DatagenError(f"--name '{name}': use lowercase letters and digits only, starting with a letter "
                           f"(BOP result files are named METHOD_DATASET-SPLIT.csv, so '_' and '-' are not allowed)")
    if name in RESERVED:
        raise DatagenError(f"--name '{name}' is a BOP dataset the trainers special-case; choose another name")
    return name


def _obj_names(src: BopDataset, obj_ids: list[int]) -> dict[int, str]:
    names = {}
    if src.has_file("models/names.json"):
        names = {int(v): re.sub(r"[^a-z0-9]", "", str(k).lower()) for k, v in src.file("models/names.json").items()}
    out = {}
    for oid in obj_ids:
        n = names.get(oid) or f"obj{oid:06d}"
        out[oid] = n if n not in out.values() else f"{n}{oid}"
    return out


def _write_models(src_ds: BopDataset, out_ds: BopDataset, id_map: dict[int, int],
                  names: dict[int, str]) -> dict[int, MeshData]:
    """models/ (renamed to the new ids, textures kept) and models_eval/ (geometry only, as BOP ships it)."""
    src, tmp = src_ds.root, out_ds.root
    info = src_ds.models_info()
    for d in ("models", "models_eval"):  # rewritten on every (resumed) run: small, and never half-linked
        shutil.rmtree(tmp / d, ignore_errors=True)
    meshes = {}
    new_info, new_names = {}, {}
    for old, new in id_map.items():
        ply = src / "models" / f"obj_{old:06d}.ply"
        mesh = read_ply(ply)
        meshes[new] = mesh
        tex_name = None
        if mesh.texture is not None:
            tex_name = f"obj_{new:06d}{mesh.texture.suffix}"
            link_or_copy(mesh.texture, tmp / "models" / tex_name)
        if old == new:
            link_or_copy(ply, tmp / "models" / ply.name)
        else:
            write_ply(tmp / "models" / f"obj_{new:06d}.ply", mesh, tex_name)
        write_ply(tmp / "models_eval" / f"obj_{new:06d}.ply", MeshData(mesh.vertices, mesh.faces, mesh.normals))
        new_info[str(new)] = info[str(old)]
        new_names[names[old]] = new
    for d in ("models", "models_eval"):
        write_json_atomic(tmp / d / "models_info.json", new_info)
    write_json_atomic(tmp / "models" / "names.json", new_names)
    out_ds.known(tmp / "models" / "models_info.json", new_info)  # JSON types only: what a read gives back
    return meshes


def _coded_models(meshes: dict[int, MeshData], tmp: Path, progress: bool) -> dict[int, CodedModel]:
    """ZebraPose's coded vertices per object, written as Class_CorresPoint + a vertex-coloured mesh."""
    out = {}
    gdir = tmp / "models_GT_color"
    for oid, mesh in tqdm(meshes.items(), desc="surface codes", unit="obj", disable=not progress):
        v, f = dense_vertices(mesh.trimesh(), 2 ** CODE_BITS)
        ids = surface_codes(v, CODE_BITS)
        cm = CodedModel(v, f, ids, CODE_BITS)
        lines = [f"{2 ** CODE_BITS} 2 {CODE_BITS}"] + [f"{i} {c[0]:.6f} {c[1]:.6f} {c[2]:.6f}"
                                                       for i, c in enumerate(cm.centres)]
        write_bytes_atomic(gdir / f"Class_CorresPoint{oid:06d}.txt", ("\n".join(lines) + "\n").encode())
        colors = np.stack([ids & 0xFF, (ids >> 8) & 0xFF, (ids >> 16) & 0xFF], 1).astype(np.uint8)
        write_ply(gdir / f"obj_{oid:06d}.ply", MeshData(v, f, colors=colors))
        out[oid] = cm
    return out


def _remap_gt(gt: dict, id_map: dict[int, int]) -> dict:
    return {k: [dict(inst, obj_id=id_map[inst["obj_id"]]) for inst in v] for k, v in gt.items()}


def oracle_detections(split_dir: Path, targets: list[dict], dataset: BopDataset | None = None) -> dict:
    """Detections from the ground truth, in GDR-Net's / ZebraPose's format: {"scene/im": [{"obj_id",
    "bbox_est": bbox_visib [x, y, w, h], "score": visib_fract, "time": 0}]} for the instances with
    visib_fract >= 0.1, and an (empty) entry for every target image so no loader misses a key.
    `dataset`: the handle of split_dir's dataset a command has open."""
    out: dict[str, list] = {}
    ds = dataset if dataset is not None else open_dataset(split_dir.parent)
    for t in targets:
        sid, im = t["scene_id"], t["im_id"]
        sd = split_dir / f"{sid:06d}"
        gt, info = ds.gt(sd), ds.gt_info(sd)
        key = f"{sid}/{im}"
        if key in out:
            continue
        out[key] = [{"obj_id": g["obj_id"], "bbox_est": [int(x) for x in inf["bbox_visib"]],
                     "score": round(float(inf["visib_fract"]), 4), "time": 0.0}
                    for g, inf in zip(gt[str(im)], info[str(im)]) if inf["visib_fract"] >= 0.1]
    return out


def _export_scene(src: BopDataset, out: BopDataset, sd: Path, dst: Path, split: str, trainer: str,
                  id_map: dict[int, int], meshes: dict, coded: dict, jpg_quality: int, shape: tuple[int, int]) -> dict:
    """One scene folder (+ its xyz_crop or code-label folder), each renamed into place when complete. Its
    labels are handed to `out`, the export's handle, for the steps after (detections, the trainers' files)."""
    train = split.startswith("train")
    gt = src.gt(sd)
    cams = src.camera(sd)
    part = dst.parent / f".part_{dst.name}"
    shutil.rmtree(part, ignore_errors=True)
    stats = {"images": 0, "instances": 0, "jpg_reencoded": 0}
    extra_dir = None
    if train and trainer in ("gdrnet", "gdrnpp"):
        extra_dir = dst.parent / "xyz_crop" / sd.name
    elif train and trainer == "zebrapose":
        extra_dir = dst.parent.parent / f"{split}_GT" / sd.name
    extra_part = None
    if extra_dir is not None:
        extra_part = extra_dir.parent / f".part_{extra_dir.name}"
        shutil.rmtree(extra_part, ignore_errors=True)
        extra_part.mkdir(parents=True)
    for k in sorted(gt, key=int):
        im = int(k)
        rgb = find_image(sd, "rgb", im)
        if rgb is None:
            raise DatagenError(f"{sd / 'rgb'}: image {im:06d} missing (it is in scene_gt.json)")
        if train and trainer in ("gdrnet", "gdrnpp") and rgb.suffix.lower() != ".jpg":
            write_image_atomic(part / "rgb" / f"{im:06d}.jpg", read_image(rgb), jpg_quality)
            stats["jpg_reencoded"] += 1
        else:
            link_or_copy(rgb, part / "rgb" / rgb.name)
        stats["images"] += 1
        if extra_part is None:
            continue
        K, _ = camera_K(cams, k, sd / "scene_camera.json")
        for i, inst in enumerate(gt[k]):
            oid = id_map[inst["obj_id"]]
            R, t = label_pose(inst, f"{sd / 'scene_gt.json'}: image {k} instance {i}")
            hits = cast_object(meshes[oid], K, R, t, shape)
            if trainer == "zebrapose":
                img = code_image(shape, hits.ys, hits.xs, coded[oid].classify(hits.points))
                ok, buf = cv2.imencode(".png", img)
                if not ok:
                    raise DatagenError(f"{extra_part}: could not encode the label image of {im:06d}_{i:06d}")
                write_bytes_atomic(extra_part / f"{im:06d}_{i:06d}.png", buf.tobytes())
            else:
                write_bytes_atomic(extra_part / f"{im:06d}_{i:06d}-xyz.pkl",
                                   pickle.dumps(xyz_crop(hits, shape), protocol=4))
            stats["instances"] += 1
    for d in ("depth", "mask", "mask_visib"):
        if (sd / d).is_dir():
            link_tree(sd / d, part / d)
    for f in ("scene_camera.json", "scene_gt_info.json", "scene_markers.json"):
        if (sd / f).is_file():
            link_or_copy(sd / f, part / f)
    if all(a == b for a, b in id_map.items()):
        link_or_copy(sd / "scene_gt.json", part / "scene_gt.json")
        new_gt = gt
    else:
        new_gt = _remap_gt(gt, id_map)
        write_json_atomic(part / "scene_gt.json", new_gt)
    if extra_part is not None:
        shutil.rmtree(extra_dir, ignore_errors=True)
        extra_part.rename(extra_dir)
    part.rename(dst)  # the scene folder last: its presence marks the scene done
    out.known(dst / "scene_gt.json", new_gt)  # JSON types only: what reading the file gives back
    if (sd / "scene_gt_info.json").is_file():
        out.known(dst / "scene_gt_info.json", src.gt_info(sd))  # the same bytes, linked
    return stats


def _options(src: BopDataset, trainer: str, name: str, fps_count: int, jpg_quality: int) -> dict:
    return {"version": EXPORT_VERSION, "source": str(src.root.resolve()), "trainer": trainer, "name": name,
            "fps_count": fps_count, "jpg_quality": jpg_quality, "inputs": src.fingerprint(src.root)}


def export_dataset(src: str | Path, out: str | Path, trainer: str, name: str | None = None, fps_count: int = 64,
                   jpg_quality: int = 95, progress: bool = True) -> dict:
    """Export a datagen (BOP) dataset for `trainer`; returns the manifest written to OUT/export.json."""
    src, out = Path(src), Path(out)
    if trainer not in TRAINERS:
        raise DatagenError(f"--for must be one of {', '.join(TRAINERS)}, got '{trainer}'")
    for f in ("camera.json", "models/models_info.json"):
        if not (src / f).is_file():
            raise DatagenError(f"{src / f}: missing; DATASET must be a BOP dataset written by datagen "
                               f"(render, variants or perturb output)")
    if fps_count < 1:
        raise DatagenError(f"--fps-count must be >= 1, got {fps_count}")
    if not 1 <= jpg_quality <= 100:
        raise DatagenError(f"--jpg-quality must be in 1..100, got {jpg_quality}")
    out = check_out(out, "--out", inputs=(src,))
    name = dataset_name(src, name)
    ds = open_dataset(src)  # one handle: validation reads each label once, the export reuses it
    require_valid(src, why="; an export is built from it", dataset=ds)
    opts = _options(ds, trainer, name, fps_count, jpg_quality)
    lock = out.parent / f".{out.name}.lock"
    with output_lock(out.parent, lock_file=lock):
        return _export_locked(ds, out, trainer, name, fps_count, opts, jpg_quality, progress)


def _export_locked(src_ds, out, trainer, name, fps_count, opts, jpg_quality, progress) -> dict:
    from .snippets import write_snippets
    src = src_ds.root
    if out.is_dir() and not any(out.iterdir()):
        out.rmdir()  # an empty folder made beforehand is fine
    if out.exists():
        manifest = out / "export.json"
        done = read_json(manifest) if manifest.is_file() else None
        if done is not None and {k: done.get(k) for k in opts} == opts:
            log.info("%s: already exported with these options", out)
            return done
        raise DatagenError(f"{out}: exists and is not an export of {src} as it is now with these options "
                           f"(other options, or the source changed since); delete it to rebuild, or choose a new --out")
    splits = src_ds.splits
    if not splits:
        raise DatagenError(f"{src}: no split with scenes (e.g. train_pbr/000000/scene_gt.json)")
    cam = src_ds.file("camera.json")
    shape = (int(cam["height"]), int(cam["width"]))
    src_ids = sorted(int(k) for k in src_ds.models_info())
    id_map = {old: new for new, old in enumerate(src_ids, start=1)}
    names = _obj_names(src_ds, src_ids)
    tmp = out.parent / f".tmp_{out.name}"
    out_ds = BopDataset(tmp)  # the export as it is written: what it writes is handed to it, not read back
    tmp.mkdir(parents=True, exist_ok=True)
    old_opts = tmp / "export_options.json"
    if old_opts.is_file() and read_json(old_opts) != opts:
        shutil.rmtree(tmp)
        tmp.mkdir(parents=True)
    write_json_atomic(old_opts, opts)
    (tmp / "camera.json").unlink(missing_ok=True)
    link_or_copy(src / "camera.json", tmp / "camera.json")
    meshes = _write_models(src_ds, out_ds, id_map, names)
    coded = {}
    if trainer == "zebrapose":
        coded = _coded_models(meshes, tmp, progress)
    else:
        fps = {str(oid): fps_entry(dense_vertices(m.trimesh(), 2 ** 14)[0], m.vertices,
                                   sorted(set(FPS_COUNTS) | {fps_count})) for oid, m in meshes.items()}
        write_bytes_atomic(tmp / "models" / "fps_points.pkl", pickle.dumps(fps, protocol=4))
    stats = {"images": 0, "instances": 0, "jpg_reencoded": 0}
    tms = {oid: m.trimesh() for oid, m in meshes.items()}  # one ray-casting structure per object
    scene_ids: dict[str, list[int]] = {}
    for split in splits:
        scenes = src_ds.scenes(split)
        scene_ids[split] = [int(sd.name) for sd in scenes]
        (tmp / split).mkdir(exist_ok=True)
        for sd in tqdm(scenes, desc=f"export {split}", unit="scene", disable=not progress):
            dst = tmp / split / sd.name
            if dst.is_dir():
                continue
            for key, v in _export_scene(src_ds, out_ds, sd, dst, split, trainer, id_map, tms, coded, jpg_quality,
                                        shape).items():
                stats[key] += v
        tsrc = targets_file(src, split)
        src_targets = src_ds.targets(split)
        if src_targets is not None:
            targets = [dict(t, obj_id=id_map[t["obj_id"]]) for t in src_targets]
            write_json_atomic(tmp / tsrc.name, targets)
            out_ds.known(tmp / tsrc.name, targets)
            write_json_atomic(tmp / split / "test_bboxes" / f"oracle_{name}_{split}.json",
                              oracle_detections(tmp / split, targets, out_ds))
    write_snippets(out_ds, trainer, name, names={id_map[o]: n for o, n in names.items()}, scene_ids=scene_ids,
                   cam=cam, fps_count=fps_count)
    rep = validate(tmp)
    if not rep.ok:
        raise DatagenError(f"{tmp}: the export does not validate ({len(rep.problems)} problems), "
                           f"first: {rep.problems[0]}")
    usage = disk_usage(tmp, besides=src)
    manifest = opts | {"id_map": {str(k): v for k, v in id_map.items()},
                       "objects": {str(id_map[o]): n for o, n in names.items()}, "splits": scene_ids, "counts_this_run": stats,
                       "disk": {"apparent_bytes": usage["apparent"], "new_bytes": usage["actual"]}}
    (tmp / "export_options.json").unlink()
    # validate finds a file changed in place since (through a shared link); export.json, which says
    # what this run did, is left out, so a resumed export records what an uninterrupted one does
    write_content_record(tmp, "export")
    write_json_atomic(tmp / "export.json", manifest)
    tmp.rename(out)
    return manifest
