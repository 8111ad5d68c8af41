"""Trained models side by side on a real BOP test split: does training on our images work on photos?

`datagen real-test` takes finished `datagen train` runs (e.g. one on renders of the realistic style,
one on the randomised style) and a real split as the benchmarks ship it (rgb/, scene_gt.json,
scene_camera.json, scene_gt_info.json; no depth or masks needed; per-image K). The split is seen
through the same renumbered view as the study's (datagen.pose.realtest.build_view), every run predicts
it, the first run's training mean pose gives the floor, and every pair is compared on the same
instances with paired bootstrap CIs (datagen.pose.stats), overall and per object.
"""
from __future__ import annotations

import hashlib
import json
import os
import shutil
from pathlib import Path

import logging

import numpy as np

from ..errors import DatagenError
from ..fileio import dumps_json, read_json, record_scope, write_bytes_atomic, write_json_atomic
from ..bop.dataset import BopDataset, open_dataset
from ..guard import LOCK, check_out, file_digest, output_lock, read_record
from .evaluate import GroundTruth, evaluate_files
from ..rest import WITHIN_DEG, coverage, model_vertices, real_ups, rendered_ups, rest_prior_body
from .realtest import parse_spec, view_of
from .stages import stage_lines
from .stats import compare, instance_values, verdict
from .weights import pick_device

FLOOR = "mean pose"
STAGES_VERSION = 1  # what the errors by stage are computed with: a change remakes them from the kept CSVs
log = logging.getLogger("datagen.real_test")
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


OWN = ".real-test.datagen.json"  # what this command wrote in its --out: files and what each CSV was made from
OWN_TOP = {OWN, ".view.datagen.json", LOCK, "real_test.json", "real_test.md", "rest_prior.json", "view", "results"}


def result_name(label: str, i: int) -> str:
    """The CSV of a label's i-th run: the label itself where it is a safe file name, else its safe form
    and a digest of the label (`x/y` and `x_y` never share a file)."""
    safe = "".join(ch if ch.isalnum() or ch in "_-." else "_" for ch in label)
    if safe != label or safe.startswith("."):
        safe = f"{safe.lstrip('.')}~{hashlib.sha256(label.encode()).hexdigest()[:8]}"
    return f"{safe}-{i}.csv"


def _own_record(out: Path) -> dict:
    try:
        rec = json.loads((out / OWN).read_text())
        return rec if isinstance(rec, dict) and isinstance(rec.get("results"), dict) else {"results": {}}
    except (OSError, ValueError):
        return {"results": {}}


def _check_own_out(out: Path) -> dict:
    """--out is empty, new, or this command's own earlier output, unchanged: a folder holding anything else
    (a user's notes in view/, their own real_test.md, a dataset) is refused before anything is written.
    Returns the folder's record."""
    if not out.is_dir() or not any(out.iterdir()):
        return {"results": {}}
    rec = _own_record(out)
    view = read_record(out / "view") or {}
    if not (out / OWN).is_file() and view.get("stage") == "real-test view" and "version" not in view:
        raise DatagenError(f"--out {out}: an output of an older `datagen real-test`, from before it recorded what it "
                           f"wrote; which files are its own cannot be told, so nothing is replaced: use a new --out "
                           f"(or delete this one)")
    mine = {**{f"results/{n}": r.get("digest") for n, r in rec["results"].items()},
            **{n: d for n, d in rec.get("files", {}).items()}}
    mine.update({f"view/{n}": d for n, d in (view.get("files") or {}).items()})
    theirs, stale = [], []
    for dirpath, dirs, files in os.walk(out):
        d = Path(dirpath)
        for n in dirs + files:
            q = d / n
            rel = q.relative_to(out).as_posix()
            if "/" not in rel and rel in OWN_TOP and (rel in (OWN, LOCK, ".view.datagen.json")
                                                      or (q.is_dir() and not q.is_symlink())):
                continue
            if view.get("pending") and rel.startswith("view/"):
                continue  # a view a killed run was putting in place: all of it is this command's
            if rel.startswith((".view.tmp_", ".view.old_")) or (
                    rel.rpartition("/")[0] in ("", "results") and n.startswith(".") and n.endswith(".tmp")):
                stale.append(q)  # a killed run's temporaries: ours, and no other writer holds the lock
                continue
            if rel in mine and mine[rel] is None and q.is_file() and not q.is_symlink():
                continue  # a file this command was writing when it was stopped
            want = mine.get(rel)
            got = "link" if q.is_symlink() else "dir" if q.is_dir() else None
            if want is None or (got or file_digest(q)) != want:
                theirs.append(rel)
    if theirs:
        n = len(theirs)
        raise DatagenError(f"--out {out}: holds {', '.join(theirs[:4])}{' ...' if n > 4 else ''} ({n} "
                           f"{'entry' if n == 1 else 'entries'}) that `datagen real-test` did not write there (or "
                           f"that changed since), and a run would replace or delete; choose a new or empty folder, "
                           f"or move them")
    for q in stale:
        if q.is_dir() and not q.is_symlink():
            shutil.rmtree(q, ignore_errors=True)
        else:
            q.unlink(missing_ok=True)
    return rec


def _run_key(label: str, run: Path, view_inputs: str, cfg: dict, training: BopDataset | None) -> dict:
    """What a CSV was predicted from: the run's weights and record by content, the view's inputs (`cfg`: the
    run's config; `training`: the handle of its training dataset, for the floor)."""
    return {"label": label, "run": str(run.resolve()), "model": file_digest(run / "model.pt"),
            "run_json": file_digest(run / "run.json"), "view": view_inputs, "baseline": label == FLOOR,
            # the floor is the mean pose of the run's training labels
            "train_labels": training.fingerprint(training.root / cfg.get("split", "train_pbr"))
            if label == FLOOR else None}


@record_scope()
def run_real_test(runs: dict[str, list[Path]], real: str, out: str | Path, device: str = "auto",
                  floor: bool = True, renders: str | None = None) -> dict:
    """Predict, evaluate and compare; writes OUT/real_test.json and .md. Reruns redo only what changed
    (a CSV is reused only for the same run by content and the same view). `renders` (DIR[:SPLIT]): held-out
    renders whose errors by stage (datagen.pose.stages) stand beside the real split's; default the first
    run's training dataset's test split, where there is one."""
    root, split = parse_spec(real, "--real")
    all_runs = [r for rs in runs.values() for r in rs]
    first = all_runs[0]
    records = {r: read_json(r / "run.json", "run record") for r in all_runs}  # each run's record, read once
    datasets = []
    for r in all_runs:
        ds = records[r].get("config", {}).get("dataset")
        if isinstance(ds, str) and ds.strip() and Path(ds) not in datasets:
            datasets.append(Path(ds))
    held = parse_spec(renders, "--renders") if renders else None
    out = check_out(out, "--out", inputs=(root, *all_runs, *datasets, *([held[0]] if held else [])))
    ours = (records[first].get("config") or {}).get("dataset")
    if not (isinstance(ours, str) and ours.strip()):
        raise DatagenError(f"{first / 'run.json'}: names no training dataset (config.dataset); the view of the real "
                           f"split and the floor need it: retrain with `datagen train`")
    ours = Path(ours)
    if not (ours / "models").is_dir():
        raise DatagenError(f"{first / 'run.json'}: its training dataset {ours} has no models/ any more; the view of "
                           f"the real split needs the models the run was trained on")
    if held is None and (ours / "test").is_dir():
        held = (ours, "test")
    with output_lock(out):
        rec = _check_own_out(out)
        return _run_locked(runs, records, root, split, out, ours, first, rec, device, floor, held)


def _run_locked(runs, records: dict, root: Path, split: str, out: Path, ours: Path, first: Path, rec: dict,
                device: str, floor: bool, held: tuple[Path, str] | None) -> dict:
    from .predict import predict
    view = out / "view"
    trained = {}  # each run's training dataset, opened once (the view's match, the floor's mean pose, the rest
    # coverage, the held-out renders where they are its test split)
    for r in records.values():
        d = (r.get("config") or {}).get("dataset")
        if isinstance(d, str) and d.strip():
            trained.setdefault(d, open_dataset(Path(d)))
    # the view's record: read once (record_scope)
    info, view_inputs = view_of(ours, root, split, view, ours_ds=trained.get(str(ours)))
    vds = open_dataset(view)  # the view, opened once: every run predicts it and is scored on it
    gt = GroundTruth(vds, split)
    (out / "results").mkdir(parents=True, exist_ok=True)
    evals: dict[str, list[dict]] = {}
    csvs: dict[str, list[str]] = {}
    stages: dict[str, list[dict]] = {}  # errors by stage (datagen.pose.stages), per run
    truths: dict = {}  # each split's truth for them, made once
    held_stages: dict[str, list[dict]] = {}
    todo = [(label, i, run) for label, rs in runs.items() for i, run in enumerate(rs)]
    if floor:
        todo.append((FLOOR, 0, first))
    for label, i, run in todo:
        name = result_name(label, i)
        csv = out / "results" / name
        cfg = records[run].get("config", {})
        training = trained.get(cfg.get("dataset"))
        key = _run_key(label, run, view_inputs, cfg, training)
        done = rec["results"].get(name)
        if not (done and done.get("key") == key and csv.is_file() and file_digest(csv) == done.get("digest")):
            rec["results"][name] = {"key": None, "digest": None}  # ours while it is written: a kill keeps it so
            write_json_atomic(out / OWN, rec)
            predict(run, vds, csv, split=split, device=device, baseline="mean" if label == FLOOR else None,
                    record=records[run], training=training)
            rec["results"][name] = {"key": key, "digest": file_digest(csv)}
            write_json_atomic(out / OWN, rec)
        res = evaluate_files(vds, split, csv, gt=gt)
        evals.setdefault(label, []).append(res)
        csvs.setdefault(label, []).append(str(csv))
        stages.setdefault(label, []).append(_stages(out, rec, name, run, label, records[run], res, vds, split, device,
                                                    truths))
        if held is not None and label != FLOOR:  # the same figures on held-out renders
            held_stages.setdefault(label, []).append(_held_stages(out, rec, name, run, label, records[run], held,
                                                                  device, truths, trained))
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
    names = _names(vds)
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
               "training": {label: [_training(records[r]) for r in rs] for label, rs in runs.items()},
               "rest_coverage": _rest_coverage(runs, records, trained, vds, split),
               "tables": tables, "comparisons": comparisons,
               "stages": {label: {"real": stages[label],
                                  "renders": held_stages.get(label)} for label in labels},
               "renders": None if held is None else f"{held[0]}:{held[1]}"}
    files = {"real_test.json": (dumps_json(summary) + "\n").encode(), "real_test.md": markdown(summary).encode()}
    cov = next((c for c in summary["rest_coverage"].values() if c), None)
    if cov:  # the split's rest orientations, for a recipe's physics.rest_prior (target_rest: prior)
        files["rest_prior.json"] = (dumps_json(rest_prior_body(cov, f"{root}:{split}")) + "\n").encode()
    rec["files"] = {**rec.get("files", {}), **{n: None for n in files}}  # ours while they are written
    write_json_atomic(out / OWN, rec)
    for n, body in files.items():
        write_bytes_atomic(out / n, body)
    if "rest_prior.json" not in files:  # an earlier run's (checked to be this command's), of a split that gave one
        (out / "rest_prior.json").unlink(missing_ok=True)
    rec["files"] = {n: file_digest(out / n) for n in files}
    write_json_atomic(out / OWN, rec)
    return summary


def _stages(out: Path, rec: dict, name: str, run: Path, label: str, run_rec: dict, res: dict, ds: BopDataset,
            split: str, device: str, truths: dict) -> dict:
    """The run's errors by stage on `ds`'s split (`res`: its evaluation there): kept in the record beside the
    CSV they come from, remade when the CSV was. `truths`: each split's SplitTruth, made once per command."""
    from .predict import load_run_model
    from .stages import SplitTruth, map_errors, stage_errors
    entry = rec["results"][name]
    made_of = f"{entry.get('digest')}:{STAGES_VERSION}"
    if entry.get("stages") is not None and entry.get("stages_of") == made_of:
        return entry["stages"]
    maps = None
    if label != FLOOR and run_rec["config"].get("estimator", "regress") == "gdr":
        dev = pick_device(device)
        obj_ids = run_rec["config"]["obj_ids"]
        if (ds.root, split) not in truths:
            truths[ds.root, split] = SplitTruth(ds, split)
        maps = map_errors(load_run_model(run, run_rec, dev), truths[ds.root, split],
                          {o: i for i, o in enumerate(obj_ids)},
                          {int(k): float(v["diameter"]) for k, v in ds.models_info().items()}, dev)
    got = stage_errors(res["instances"], maps)
    entry |= {"stages": got, "stages_of": made_of}
    write_json_atomic(out / OWN, rec)
    return got


def _held_stages(out: Path, rec: dict, name: str, run: Path, label: str, run_rec: dict, held: tuple[Path, str],
                 device: str, truths: dict, handles: dict) -> dict:
    """The run's errors by stage on held-out renders: predicted into results/NAME.renders.csv (kept while the
    run and the renders are unchanged), evaluated, then as _stages. `handles`: datasets the command has open,
    by path (the renders are often a run's training dataset)."""
    from .predict import predict
    root, split = held
    ds = handles.get(str(root)) or handles.setdefault(str(root), open_dataset(root))
    hname = name[:-len(".csv")] + ".renders.csv"
    csv = out / "results" / hname
    key = {"run": str(run.resolve()), "model": file_digest(run / "model.pt"), "run_json": file_digest(run / "run.json"),
           "renders": f"{root.resolve()}:{split}", "labels": ds.fingerprint(root / split, root / "models")}
    done = rec["results"].get(hname)
    if not (done and done.get("key") == key and csv.is_file() and file_digest(csv) == done.get("digest")):
        rec["results"][hname] = {"key": None, "digest": None}
        write_json_atomic(out / OWN, rec)
        try:
            predict(run, ds, csv, split=split, device=device, record=run_rec)
        except DatagenError as e:  # renders of other objects than this run's: its row stands without them
            del rec["results"][hname]
            write_json_atomic(out / OWN, rec)
            log.warning("%s: no errors by stage on the held-out renders %s:%s (%s)", label, root, split, e)
            return None
        rec["results"][hname] = {"key": key, "digest": file_digest(csv)}
        write_json_atomic(out / OWN, rec)
    if (root, split, "gt") not in truths:
        truths[root, split, "gt"] = GroundTruth(ds, split)
    res = evaluate_files(ds, split, csv, gt=truths[root, split, "gt"])
    return {"table": res["overall"], **_stages(out, rec, hname, run, label, run_rec, res, ds, split, device, truths)}


def _rest_coverage(runs: dict[str, list[Path]], records: dict, trained: dict, view: BopDataset, split: str) -> dict:
    """Per training set (its first run's dataset), how its rest orientations cover the real split's
    (datagen.rest): {label: {obj_id: {...}}}, and the real split's own under "real"."""
    real = real_ups(view.root / split, model_vertices(view.root / "models", view.models_info()), dataset=view)
    got = {}
    for label, rs in runs.items():
        cfg = records[rs[0]].get("config", {})
        try:
            got[label] = coverage(rendered_ups(trained[cfg["dataset"]], cfg.get("split", "train_pbr")), real)
        except (KeyError, TypeError, DatagenError):  # its training set moved or gone: predictions need it not
            got[label] = {}
    return got


def _names(view: BopDataset) -> dict[str, str]:
    f = "models/names.json"
    return {str(v): k for k, v in view.file(f).items()} if view.has_file(f) else {}


def _training(rec: dict) -> dict:
    cfg = rec.get("config", {})
    return {"dataset": cfg.get("dataset"), "instances": rec.get("instances"), "epochs": len(rec.get("loss_history", [])),
            "seconds": rec.get("seconds"), "estimator": cfg.get("estimator"),
            "encoder": cfg.get("encoder", "scratch"), "augment": cfg.get("augment", "basic")}


def _mean_table(rows: list[dict]) -> dict:
    """Mean over seeds of each metric (and the seeds' spread of ADD-(S))."""
    got = {m: float(np.mean([r[m] for r in rows])) for m in METRICS}
    got["instances"] = rows[0]["instances"]
    got["add_s_seeds"] = [r["add_s"] for r in rows]
    return got


def _coverage_lines(s: dict) -> list[str]:
    """The rest-orientation table: a training set that never shows an object resting as the photos do
    cannot be expected to find its pose there."""
    cov = s.get("rest_coverage") or {}
    labels = [lab for lab in cov if cov[lab]]
    if not labels:
        return []
    objs = list(cov[labels[0]])
    lines = ["", f"How the objects rest: the photos' table normal in each object's frame (mean and median spread "
                 f"about it, over the images with three or more objects) and the share of each training set's "
                 f"instances whose own up lies within {WITHIN_DEG:g} degrees of it.", "",
             "| object | real up (object frame) | spread | " + " | ".join(f"{lab}: share" for lab in labels) + " |",
             "|---|---|---|" + "---|" * len(labels)]
    for o in objs:
        r = cov[labels[0]][o]
        shares = [cov[lab][o]["train_share_within_deg"] for lab in labels]
        lines.append(f"| {o} {s['names'].get(o, '')} | {', '.join(f'{x:+.2f}' for x in r['real_up'])} | "
                     f"{r['real_spread_deg']:.1f} deg | " +
                     " | ".join("n/a" if v is None else f"{v:.0f} %" for v in shares) + " |")
    return lines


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
                f"({(t['seconds'] or 0) / 60:.1f} min), encoder {t.get('encoder', 'scratch')}, augment "
                f"{t.get('augment', 'basic')}" for t in tr))
    lines += _coverage_lines(s)
    lines += stage_lines(s, METRICS)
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
