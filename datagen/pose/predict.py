"""`datagen predict`: a finished run's poses for every target of a split, as a BOP results CSV.

The run's record says which estimator it is (gdr or regress) and which objects it knows; the split's
boxes come from its scene_gt_info.json (bbox_visib, an oracle detector). `baseline="mean"` predicts the
training set's mean pose for every crop: the floor a learned estimator must clear.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from ..bop.dataset import BopDataset, open_dataset
from ..errors import DatagenError
from ..fileio import read_json
from .coords import load_models
from .data import ImageCache, load_items, make_sample
from .evaluate import write_results_csv
from .gdr import DEFAULT_SOLVER, DEFAULT_TTA, SOLVERS, TTA_VIEWS, GDRNet, gdr_sample, head_pose, map_pixels, mean_pose, solve_pnp
from .model import PoseNet
from .train import CROP, ObjectTables, dataset_fingerprint
from .weights import MODEL_KEYS, load_state, load_weights, pick_device


def _check_run_matches(run: Path, dataset: BopDataset, rec: dict | None = None) -> dict:
    if not (run / "model.pt").is_file() or not (run / "run.json").is_file():
        raise DatagenError(f"{run}: no finished training run (model.pt, run.json); train it with `datagen train`")
    rec = read_json(run / "run.json") if rec is None else rec
    fp = dataset_fingerprint(dataset)
    trained = rec["config"]["fingerprint"]["objects"]
    missing = {k: v for k, v in trained.items() if fp["objects"].get(k) != v}
    if missing:
        raise DatagenError(f"{run}: trained on a different dataset ({rec['config']['dataset']}): objects "
                           f"{sorted(missing, key=int)} have other ids or diameters in {dataset.root / 'models'}")
    return rec


def load_run_model(run: Path, rec: dict, dev) -> torch.nn.Module:
    """The run's trained network (gdr or regress, as its record says), in eval mode on `dev`."""
    fix = f"retrain {run} with `datagen train`"
    obj_ids = rec["config"]["obj_ids"]
    state = load_weights(run / "model.pt", dev, MODEL_KEYS, fix)
    if state["obj_ids"] != obj_ids:
        raise DatagenError(f"{run / 'model.pt'}: trained for objects {state['obj_ids']}, but run.json says "
                           f"{obj_ids}: the files are of different runs; {fix}")
    model = (GDRNet(len(obj_ids), encoder=rec["config"].get("encoder", "scratch"), pretrained=False)
             if rec["config"].get("estimator", "regress") == "gdr" else PoseNet(len(obj_ids))).to(dev)
    load_state(model, state, run / "model.pt", fix)
    return model.eval()


def predict(run: str | Path, dataset: str | Path | BopDataset, out_csv: str | Path, split: str = "test",
            device: str = "auto", baseline: str | None = None, solver: str | None = None, batch: int = 64,
            tta: bool | None = None, record: dict | None = None, training: BopDataset | None = None) -> int:
    """Poses for every target instance of the split (boxes from gt_info), written as a BOP results CSV.

    baseline='mean': no network; the training set's mean allocentric rotation, centre offset and
    relative depth for every crop (the floor a learned estimator must clear).
    solver (gdr runs): ransac | head | hybrid (datagen.pose.gdr); default DEFAULT_SOLVER.
    tta (gdr runs): average the head's pose over TTA_VIEWS crops of each box; default DEFAULT_TTA.
    `dataset` may be a BopDataset handle; a caller that has them open passes the run's record (`record`, its
    run.json) and the handle of its training dataset (`training`, for baseline='mean'), read once.
    """
    tta = DEFAULT_TTA if tta is None else tta
    run, dataset = Path(run), open_dataset(dataset)
    rec = _check_run_matches(run, dataset, record)
    estimator = rec["config"].get("estimator", "regress")
    solver = solver or DEFAULT_SOLVER
    if solver not in SOLVERS:
        raise DatagenError(f"--solver must be one of {', '.join(SOLVERS)}, got '{solver}'")
    dev = pick_device(device)
    obj_ids = rec["config"]["obj_ids"]
    tables = ObjectTables(dataset, obj_ids, dev)
    items = [it for it in load_items(dataset, split, targets_only=True, need_gt=False) if it.obj_id in tables.index]
    cache = ImageCache()
    mean = model = None
    if baseline == "mean":
        train_items = load_items(training if training is not None else Path(rec["config"]["dataset"]),
                                 rec["config"]["split"])
        per_obj: dict[int, list] = {}
        for it in train_items:
            per_obj.setdefault(it.obj_id, []).append(make_sample(it, cache, CROP, tables.diameter[it.obj_id], None)[1])
        mean = {o: np.mean(v, axis=0) for o, v in per_obj.items()}
    else:
        model = load_run_model(run, rec, dev)
    models = load_models(dataset, obj_ids) if estimator == "gdr" and mean is None else None
    rows = []
    views = TTA_VIEWS if (tta and models is not None) else [None]
    for b0 in range(0, len(items), batch):
        chunk = items[b0:b0 + batch]
        t0 = time.perf_counter()
        o = torch.tensor([tables.index[it.obj_id] for it in chunk], device=dev)
        heads = [[] for _ in chunk]  # the head's (R, t) from every view
        first = None
        for view in views:
            if models is not None:
                samples = [gdr_sample(it, cache, None, models[it.obj_id], tables.diameter[it.obj_id], None, view,
                                      crop=model.crop)
                           for it in chunk]
            else:
                samples = [make_sample(it, cache, CROP, tables.diameter[it.obj_id], None) for it in chunk]
            pose = xyz = logit = None
            if model is not None:
                x = torch.from_numpy(np.stack([smp[0] for smp in samples])).to(dev)
                with torch.inference_mode():
                    out = model(x, o)
                if models is not None:
                    xyz, logit, _, pose = (v.cpu().numpy() for v in out)
                else:
                    pose = out.cpu().numpy()
            for j, it in enumerate(chunk):
                c, s = samples[j][2], samples[j][3]
                p = mean[it.obj_id] if mean is not None else pose[j]
                heads[j].append(head_pose(p, it, c, s, tables.diameter[it.obj_id]))
            if first is None:
                first = (samples, xyz, logit)
        each = (time.perf_counter() - t0) / len(chunk)
        samples, xyz, logit = first
        for j, it in enumerate(chunk):
            t1 = time.perf_counter()
            R, t = mean_pose([h[0] for h in heads[j]], [h[1] for h in heads[j]]) if len(heads[j]) > 1 else heads[j][0]
            if models is not None and solver != "head":
                c, s = samples[j][2], samples[j][3]
                got = solve_pnp(xyz[j], logit[j] > 0, map_pixels(c, s), it.K, models[it.obj_id])
                if got is not None:  # too few visible pixels: the head's pose stands
                    R = got[0]
                    if solver == "ransac":
                        t = got[1]
            rows.append({"scene_id": it.scene_id, "im_id": it.im_id, "obj_id": it.obj_id, "score": 1.0, "R": R,
                         "t": t, "time": each + time.perf_counter() - t1})
    per_image: dict[tuple[int, int], float] = {}
    for r in rows:  # BOP19: `time` is the time for the whole image, the same on all its rows
        per_image[r["scene_id"], r["im_id"]] = per_image.get((r["scene_id"], r["im_id"]), 0.0) + r["time"]
    for r in rows:
        r["time"] = per_image[r["scene_id"], r["im_id"]]
    write_results_csv(Path(out_csv), rows)
    return len(rows)
