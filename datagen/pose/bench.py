"""`datagen bench-pose`: the estimators' accuracy on one variant, measured (not asserted in tests).

Trains the gdr and regress estimators on DATASET/train_pbr, predicts its markerless test split and
its own training images, adds the training set's mean pose as the floor, and reports every pose
solver with a breakdown of where the error comes from: ADD-(S) recall with the predicted rotation
and the true translation (rotation-only error) and the reverse (translation-only), and the
translation error split into lateral and depth. Boxes are the ground-truth visible boxes (an
oracle detector), so no error comes from detection.
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from ..fileio import write_bytes_atomic, write_json_atomic
from ..guard import check_out
from .evaluate import GroundTruth, evaluate, read_results_csv
from .metrics import add_or_adds, rotation_error_deg, translation_error_mm
from .predict import predict
from .train import train


def breakdown(dataset: Path, split: str, csv: Path) -> dict:
    gt = GroundTruth(dataset, split)
    rows = read_results_csv(csv, set(gt.models_info))
    res = evaluate(gt, rows)["overall"]
    est = {(r["scene_id"], r["im_id"], r["obj_id"]): r for r in rows}
    r_only, t_only, lat, dep, rot, tra = [], [], [], [], [], []
    for s, i, o, Rg, tg in gt.instances:
        e = est.get((s, i, o))
        d = gt.models_info[o]["diameter"]
        if e is None:
            r_only.append(False)
            t_only.append(False)
            continue
        pts, sym = gt.points[o], gt.symmetric[o]
        r_only.append(add_or_adds(e["R"], tg, Rg, tg, pts, sym) < 0.1 * d)
        t_only.append(add_or_adds(Rg, e["t"], Rg, tg, pts, sym) < 0.1 * d)
        dt = e["t"] - tg
        lat.append(float(np.linalg.norm(dt[:2])))
        dep.append(float(abs(dt[2])))
        rot.append(rotation_error_deg(e["R"], Rg))
        tra.append(translation_error_mm(e["t"], tg))

    def med(v):
        return float(np.median(v)) if v else None
    return {"instances": res["instances"], "add_s": res["add_s"], "auc_add_s": res["auc_add_s"],
            "auc_adds": res["auc_adds"], "median_rot_deg": med(rot), "median_trans_mm": med(tra),
            "median_lateral_mm": med(lat), "median_depth_mm": med(dep),
            "add_s_rotation_only": 100 * float(np.mean(r_only)), "add_s_translation_only": 100 * float(np.mean(t_only))}


def run_pose_bench(dataset: str | Path, out: str | Path, epochs: int, regress_epochs: int | None = None,
                   seed: int = 0, device: str = "auto", progress: bool = True, test_split: str = "test") -> dict:
    dataset = Path(dataset)
    out = check_out(out, "--out", inputs=(dataset,))
    out.mkdir(parents=True, exist_ok=True)
    rows, timings = [], {}
    for est, ep in (("gdr", epochs), ("regress", regress_epochs or epochs)):
        run = out / f"run_{est}"
        t0 = time.perf_counter()
        # basic: the figures docs/pose-and-study.md gives were measured with it, and earlier benches resume
        rec = train(dataset, run, epochs=ep, seed=seed, device=device, progress=progress, estimator=est,
                    augment="basic")
        timings[f"train {est} ({ep} epochs)"] = rec["seconds"]
        solvers = [("head", True), ("head", False), ("hybrid", True), ("ransac", False)] if est == "gdr" \
            else [(None, False)]
        for solver, tta in solvers:
            label = f"{solver}{' + TTA' if tta else ''}" if solver else "-"
            for split in (test_split, "train_pbr"):
                csv = out / f"{est}{'-' + solver if solver else ''}{'-tta' if tta else ''}_{split}.csv"
                t1 = time.perf_counter()
                n = predict(run, dataset, csv, split=split, device=device, solver=solver, tta=tta)
                timings[f"predict {est} {label} {split} (s per instance)"] = (time.perf_counter() - t1) / max(1, n)
                rows.append({"estimator": est, "solver": label, "split": split, "epochs": ep,
                             "train_seconds": rec["seconds"]} | breakdown(dataset, split, csv))
        if est == "gdr":
            for split in (test_split, "train_pbr"):
                csv = out / f"meanpose_{split}.csv"
                predict(run, dataset, csv, split=split, device=device, baseline="mean")
                rows.append({"estimator": "mean pose (floor)", "solver": "-", "split": split, "epochs": 0,
                             "train_seconds": 0.0} | breakdown(dataset, split, csv))
        timings[f"{est} total"] = time.perf_counter() - t0
    summary = {"dataset": str(dataset), "rows": rows, "seconds": timings}
    write_json_atomic(out / "bench_pose.json", summary)
    write_bytes_atomic(out / "bench_pose.md", markdown(summary).encode())
    return summary


def _f(x, nd=1):
    return "-" if x is None else f"{x:.{nd}f}"


def markdown(summary: dict) -> str:
    lines = [f"# Pose estimators on {summary['dataset']}", "",
             "Oracle boxes (the visible box from scene_gt_info.json). `R only` / `t only`: ADD-(S) recall with the "
             "predicted rotation and the true translation, and the reverse. TTA: the head's pose averaged over 9 "
             "shifted and scaled crops of the box.", "",
             "| estimator | solver | split | instances | ADD-(S) | AUC ADD-(S) | AUC ADD-S | median R (deg) | "
             "median t (mm) | lateral / depth (mm) | R only | t only | train (s) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in summary["rows"]:
        lines.append(f"| {r['estimator']} | {r['solver']} | {r['split']} | {r['instances']} | {_f(r['add_s'])} | "
                     f"{_f(r['auc_add_s'])} | {_f(r['auc_adds'])} | {_f(r['median_rot_deg'])} | "
                     f"{_f(r['median_trans_mm'])} | {_f(r['median_lateral_mm'])} / {_f(r['median_depth_mm'])} | "
                     f"{_f(r['add_s_rotation_only'])} | {_f(r['add_s_translation_only'])} | {r['train_seconds']:.0f} |")
    lines += ["", "| step | seconds |", "|---|---|"] + [f"| {k} | {v:.3g} |" for k, v in summary["seconds"].items()]
    return "\n".join(lines) + "\n"
