"""Writers for BOP dataset-level files (camera.json, models/) shared by every stage."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

from ..fileio import write_json_atomic
from ..links import link_or_copy
from .dataset import BopDataset, open_dataset
from ..geometry import Intrinsics
from ..objects import ObjectLibrary


def camera_json(intr: Intrinsics, depth_scale: float) -> dict:
    return {"cx": intr.cx, "cy": intr.cy, "fx": intr.fx, "fy": intr.fy, "width": intr.width,
            "height": intr.height, "depth_scale": depth_scale}


def write_models(library: ObjectLibrary, obj_ids: list[int], out_dir: Path) -> None:
    """Copy the models a dataset uses (PLY, textures) and their models_info entries."""
    out_dir.mkdir(parents=True, exist_ok=True)
    info, names = {}, {}
    for oid in sorted(set(obj_ids)):
        model = library.get(oid)
        names[model.name] = oid
        for src in [model.ply_path] + ([model.mesh.texture] if model.mesh.texture else []):
            dst = out_dir / src.name
            if not dst.exists() or dst.stat().st_size != src.stat().st_size:
                tmp = dst.with_name(f".{dst.name}.tmp")
                try:
                    shutil.copyfile(src, tmp)
                    tmp.replace(dst)
                finally:
                    tmp.unlink(missing_ok=True)  # a failed copy (a full disk) leaves no temporary
        info[str(oid)] = model.info
    write_json_atomic(out_dir / "models_info.json", info)
    write_json_atomic(out_dir / "names.json", names)  # ours, beside BOP's files: exporters name objects by it
    write_models_eval(out_dir)


def write_models_eval(models_dir: Path) -> Path:
    """`models_eval/` beside `models/`, as BOP datasets ship it and the toolkit's evaluation scripts read
    it: the same PLY files and models_info.json, hardlinked (copied where links are impossible)."""
    eval_dir = Path(models_dir).parent / "models_eval"
    eval_dir.mkdir(parents=True, exist_ok=True)
    for src in sorted(Path(models_dir).iterdir()):
        if src.suffix == ".ply" or src.name == "models_info.json":
            dst = eval_dir / src.name
            if not (dst.exists() and os.path.samefile(src, dst)):
                tmp = dst.with_name(f".{dst.name}.tmp")
                tmp.unlink(missing_ok=True)
                try:
                    link_or_copy(src, tmp)
                    tmp.replace(dst)
                finally:
                    tmp.unlink(missing_ok=True)
    return eval_dir


def test_targets(split_dir: Path, min_visib: float = 0.1, dataset: BopDataset | None = None) -> list[dict]:
    """BOP19 targets: per image and object, the instances with visib_fract >= 0.1. `dataset`: the
    BopDataset handle split_dir's dataset is open in (its scenes and labels, read once)."""
    split_dir = Path(split_dir)
    ds = dataset if dataset is not None else open_dataset(split_dir.parent)
    out = []
    for sd in ds.scenes(split_dir.name):
        gt, info = ds.gt(sd), ds.gt_info(sd)
        for k in sorted(gt, key=int):
            counts: dict[int, int] = {}
            for inst, inf in zip(gt[k], info[k]):
                if inf["visib_fract"] >= min_visib:
                    counts[inst["obj_id"]] = counts.get(inst["obj_id"], 0) + 1
            out += [{"im_id": int(k), "inst_count": c, "obj_id": o, "scene_id": int(sd.name)}
                    for o, c in sorted(counts.items())]
    return out


def targets_file(root: Path, split: str) -> Path:
    """BOP19 targets file of a test split: test_targets_bop19.json, or {split}_targets_bop19.json."""
    return Path(root) / ("test_targets_bop19.json" if split == "test" else f"{split}_targets_bop19.json")
