"""Trained models side by side on a real BOP test split: does training on our images work on photos?

`datagen real-test` takes finished `datagen train` runs (e.g. one on renders of the realistic style,
one on the randomised style) and a real split as the benchmarks ship it (rgb/, scene_gt.json,
scene_camera.json, scene_gt_info.json; no depth or masks needed; per-image K). The split is seen
through the same renumbered view as the study's (datagen.pose.realtest.build_view), every run predicts
it, the first run's training mean pose gives the floor, and every pair is compared on the same
instances with paired bootstrap CIs (datagen.pose.stats), overall and per object.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatagenError
from ..fileio import read_json, write_bytes_atomic, write_json_atomic
from ..guard import check_out, record_path
from .evaluate import evaluate_files
from .realtest import build_view, parse_spec
from .stats import compare, instance_values, verdict

FLOOR = "mean pose"
METRICS = {"add_s": "ADD-(S)", "auc_add_s": "AUC ADD-(S)", "auc_adds": "AUC ADD-S"}


def parse_runs(specs: list[str]) -> dict[str, list[Path]]:
    """LABEL=RUN, repeated; runs under one label are seeds of one training set."""
    runs: dict[str, list[Path]] = {}
    for s in specs:
        label, sep, run = s.partition("=")
        if not (sep and label.strip() and run.strip()):
            raise DatagenError(f"--run '{s}': write LABEL=RUN_FOLDER, e.g. --run realistic=output/runs/realistic")
        if label == FLOOR:
            raise DatagenError(f"--run '{s}': the label '{FLOOR}' is the floor's; choose another")
        run_p = Path(run)
        if not (run_p / "model.pt").is_file() or not (run_p / "run.json").is_file():
            raise DatagenError(f"--run '{s}': {run_p} is no finished `datagen train` run (model.pt, run.json)")
        if run_p in runs.get(label, []):
            raise DatagenError(f"--run '{s}': the same run twice under '{label}'")
        runs.setdefault(label, []).append(run_p)
    if not runs:
        raise DatagenError("give at least one --run LABEL=RUN_FOLDER")
    return runs


def _values(inst: list[dict], metric: str) -> np.ndarray:
    """Per-instance value (percent) whose mean is the metric; `inst` sorted by key. AUC of ADD-S is the
    study's AUC (stats.instance_values) on the ADD-S errors."""
    field = "adds" if metric == "auc_adds" else "add_s"
    err = np.array([np.inf if i[field] is None else i[field] for i in inst], float)
    return instance_values(err, np.array([i["diameter"] for i in inst], float),
                           "auc_add_s" if metric == "auc_adds" else metric)


def _stale(csv: Path, *deps: Path) -> bool:
    return not csv.is_file() or csv.stat().st_mtime < max(d.stat().st_mtime for d in deps)


def run_real_test(runs: dict[str, list[Path]], real: str, out: str | Path, device: str = "auto",
                  floor: bool = True) -> dict:
    """Predict, evaluate and compare; writes OUT/real_test.json and .md. Reruns redo only what changed."""
    from .train import predict
    root, split = parse_spec(real)
    all_runs = [r for rs in runs.values() for r in rs]
    out = check_out(out, "--out", inputs=(root, *all_runs))
    first = all_runs[0]
    ours = Path(read_json(first / "run.json", "run record")["config"]["dataset"])
    if not (ours / "models").is_dir():
        raise DatagenError(f"{first / 'run.json'}: its training dataset {ours} has no models/ any more; the view of "
                           f"the real split needs the models the run was trained on")
    view = out / "view"
    info = build_view(ours, root, split, view)
    (out / "results").mkdir(parents=True, exist_ok=True)
    evals: dict[str, list[dict]] = {}
    csvs: dict[str, list[str]] = {}
    todo = [(label, i, run) for label, rs in runs.items() for i, run in enumerate(rs)]
    if floor:
        todo.append((FLOOR, 0, first))
    for label, i, run in todo:
        tag = "".join(ch if ch.isalnum() else "_" for ch in label)
        csv = out / "results" / f"{tag}-{i}.csv"
        if _stale(csv, run / "model.pt", record_path(view)):
            predict(run, view, csv, split=split, device=device, baseline="mean" if label == FLOOR else None)
        evals.setdefault(label, []).append(evaluate_files(view, split, csv))
        csvs.setdefault(label, []).append(str(csv))
    labels = list(evals)
    keys = None
    per: dict[str, list[list[dict]]] = {}
    for label in labels:
        for res in evals[label]:
            inst = sorted(res["instances"], key=lambda r: (r["scene_id"], r["im_id"], r["obj_id"], r["k"]))
            k = [(r["scene_id"], r["im_id"], r["obj_id"], r["k"]) for r in inst]
            if keys is None:
                keys = k
            elif k != keys:
                raise DatagenError(f"{label}: evaluated on other instances than {labels[0]}; rerun into a new --out")
            per.setdefault(label, []).append(inst)
    objs = sorted({k[2] for k in keys})
    names = _names(view / "models")
    tables = {label: {"overall": _mean_table([r["overall"] for r in evals[label]]),
                      "per_object": {str(o): _mean_table([r["per_object"][str(o)] for r in evals[label]])
                                     for o in objs}, "csv": csvs[label]} for label in labels}
    comparisons = []
    pairs = [(a, b) for i, a in enumerate(labels) for b in labels[i + 1:]]
    for a, b in pairs:
        row = {"a": a, "b": b, "overall": {}, "per_object": {}}
        for scope, sel in [("overall", None)] + [(str(o), o) for o in objs]:
            idx = np.array([sel is None or k[2] == sel for k in keys])
            got = {}
            for m in METRICS:
                va = np.stack([_values(x, m)[idx] for x in per[a]])
                vb = np.stack([_values(x, m)[idx] for x in per[b]])
                c = compare(va, vb)
                got[m] = {"diff": c.diff, "lo": c.lo, "hi": c.hi, "verdict": verdict(c, ">")}
                if m == "add_s":
                    got[m] |= {"mcnemar_p": c.mcnemar_p, "discordant": [c.a_only, c.b_only]}
            if scope == "overall":
                row["overall"] = got
            else:
                row["per_object"][scope] = got
        comparisons.append(row)
    summary = {"real": str(root), "split": split, "view": str(view), **info, "names": names,
               "runs": {label: [str(r) for r in rs] for label, rs in runs.items()},
               "training": {label: [_training(r) for r in rs] for label, rs in runs.items()},
               "tables": tables, "comparisons": comparisons}
    write_json_atomic(out / "real_test.json", summary)
    write_bytes_atomic(out / "real_test.md", markdown(summary).encode())
    return summary


def _names(models: Path) -> dict[str, str]:
    f = models / "names.json"
    return {str(v): k for k, v in read_json(f).items()} if f.is_file() else {}


def _training(run: Path) -> dict:
    rec = read_json(run / "run.json", "run record")
    cfg = rec.get("config", {})
    return {"dataset": cfg.get("dataset"), "instances": rec.get("instances"), "epochs": len(rec.get("loss_history", [])),
            "seconds": rec.get("seconds"), "estimator": cfg.get("estimator")}


def _mean_table(rows: list[dict]) -> dict:
    """Mean over seeds of each metric (and the seeds' spread of ADD-(S))."""
    got = {m: float(np.mean([r[m] for r in rows])) for m in METRICS}
    got["instances"] = rows[0]["instances"]
    got["add_s_seeds"] = [r["add_s"] for r in rows]
    return got


def _ci(c: dict) -> str:
    return f"{c['diff']:+.1f} [{c['lo']:+.1f}, {c['hi']:+.1f}]"


def markdown(s: dict) -> str:
    labels = list(s["tables"])
    lines = [f"# Real test images: {s['real']}:{s['split']}", "",
             f"{s['images']} images, {s['instances']} instances of the objects {sorted(s['matched'].values())} "
             f"(real ids -> ours: {s['matched']}); boxes from the split's scene_gt_info.json (an oracle detector).", ""]
    for label in labels:
        if label != FLOOR:
            tr = s["training"][label]
            lines.append(f"- **{label}**: " + "; ".join(
                f"{t['instances']} training instances from {t['dataset']}, {t['epochs']} epochs "
                f"({(t['seconds'] or 0) / 60:.1f} min)" for t in tr))
    lines += ["", "| object | instances | " + " | ".join(f"{lab}: {m}" for lab in labels for m in METRICS.values()) + " |",
              "|---|---|" + "---|" * (len(labels) * len(METRICS))]
    objs = list(s["tables"][labels[0]]["per_object"])
    for o in objs + ["all"]:
        name = "all" if o == "all" else f"{o} {s['names'].get(str(o), '')}".strip()
        row = [s["tables"][lab]["overall"] if o == "all" else s["tables"][lab]["per_object"][o] for lab in labels]
        lines.append(f"| {name} | {row[0]['instances']} | " +
                     " | ".join(f"{r[m]:.1f}" for r in row for m in METRICS) + " |")
    lines += ["", "Paired differences A - B on the same instances, points, with 95 % bootstrap CIs "
              "(instances and seeds resampled); verdict of A > B.", "",
              "| A - B | scope | ADD-(S) | AUC ADD-(S) | AUC ADD-S | verdict (ADD-(S)) | verdict (AUC ADD-(S)) |",
              "|---|---|---|---|---|---|---|"]
    for c in s["comparisons"]:
        for scope, got in [("all", c["overall"])] + list(c["per_object"].items()):
            lines.append(f"| {c['a']} - {c['b']} | {scope} | " + " | ".join(_ci(got[m]) for m in METRICS) +
                         f" | {got['add_s']['verdict']} | {got['auc_add_s']['verdict']} |")
    return "\n".join(lines) + "\n"
