"""The built-in estimator: it learns, is deterministic, resumes, fine-tunes; the study end to end."""
from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time

import pytest
import torch

from datagen.pose.evaluate import evaluate_files
from datagen.pose.power import Components
from datagen.pose.stats import per_instance_errors
from datagen.pose.predict import predict
from datagen.pose.train import train

from conftest import ROOT, TINY, datagen

pytestmark = pytest.mark.slow


def test_regress_estimator_learns_beyond_the_mean_pose(tiny_dataset_320, tmp_path):
    """Fitting its training images well above the mean-pose floor shows the whole chain is right
    (crops, targets, loss, decoding). Generalisation figures come from `datagen bench-pose`.

    The bound (AUC points of ADD-S over the mean pose's 48.7) was chosen from the figure measured
    with train/predict/evaluate as below for several seeds and 1 and 2 torch threads (seeds and thread
    counts change the last digits of every float sum, as another machine does). regress at 150 epochs
    reached +12.8 to +27.5 over 12 runs (a fresh machine failed it at +19.7), so it trains 400 epochs,
    where 12 runs reached +33.3 to +43.4 (seeds 0-5 at 1 thread and 0-2 at 2; seeds 0-2 at 1 thread
    again after the room style changed, also with `--ema 0.1`): bound +20. The teabox's rotation error
    stayed at 4-58 degrees against the mean pose's 91 in every run. (gdr's pose on these 8 instances
    spread from +15.8 to +40.8 by seed after 400 epochs, 3-9 minutes: its test below checks what it
    learns, its maps, in 150.)"""
    run = tmp_path / "run"
    train(tiny_dataset_320, run, epochs=400, seed=0, device="cpu", progress=False, estimator="regress")
    predict(run, tiny_dataset_320, tmp_path / "fit.csv", split="train_pbr", device="cpu")
    predict(run, tiny_dataset_320, tmp_path / "mean.csv", split="train_pbr", device="cpu", baseline="mean")
    fit = evaluate_files(tiny_dataset_320, "train_pbr", tmp_path / "fit.csv")
    mean = evaluate_files(tiny_dataset_320, "train_pbr", tmp_path / "mean.csv")
    assert fit["overall"]["auc_add_s"] > mean["overall"]["auc_add_s"] + 20
    # rotation error is meaningful for the asymmetric tea box (obj 1), not for the can
    assert fit["per_object"]["1"]["rot_err_deg"] < mean["per_object"]["1"]["rot_err_deg"]


def _gdr_maps_on_training_crops(dataset, state, cache_dir):
    """(mean coordinate error inside the true visible mask, the same error of a constant guess (each
    crop's own mean true coordinate), mean IoU of the predicted visible mask), on the training crops
    without augmentation; `state` None: the untrained net (as seeded)."""
    import numpy as np

    from datagen.pose.coords import CoordCache, load_models
    from datagen.pose.data import ImageCache, load_items
    from datagen.pose.gdr import GDRNet, gdr_sample
    from datagen.pose.train import ObjectTables
    items = load_items(dataset, "train_pbr")
    ids = sorted({it.obj_id for it in items})
    tables = ObjectTables(dataset, ids, torch.device("cpu"))
    models = load_models(dataset, ids)
    coords, cache = CoordCache(models, cache_dir), ImageCache()
    smp = [gdr_sample(it, cache, coords, models[it.obj_id], tables.diameter[it.obj_id], None) for it in items]
    net = GDRNet(len(ids))
    if state is not None:
        net.load_state_dict(state)
    net.eval()
    with torch.inference_mode():
        xyz, logit, _, _ = (v.numpy() for v in net(torch.from_numpy(np.stack([s[0] for s in smp])),
                                                   torch.tensor([tables.index[it.obj_id] for it in items])))
    err, const, iou = [], [], []
    for b, s in enumerate(smp):
        target, vis = s[1][0], s[1][1] > 0
        err.append(np.abs(xyz[b] - target).mean(0)[vis].mean())
        const.append(np.abs(target - target[:, vis].mean(1)[:, None, None]).mean(0)[vis].mean())
        iou.append((vis & (logit[b] > 0)).sum() / max(1, (vis | (logit[b] > 0)).sum()))
    return float(np.mean(err)), float(np.mean(const)), float(np.mean(iou))


def test_gdr_learns_its_coordinate_maps_and_masks(tiny_dataset_320, tmp_path):
    """gdr's chain from crops to targets to loss: after 150 epochs (batch 4, lr 3e-3) on the 8 training
    instances its coordinate maps on the unaugmented training crops beat a constant guess and
    its visible masks overlap the true ones. PnP from exact maps is tested in test_gdr.py, the pose end
    to end by the tiny study. Measured as here (coordinates in [0, 1] of the model's box): seeds 0-2 at 1
    thread and seed 0 at 2 reached an error of 0.57, 0.70, 0.63 and 0.58 times the constant guess's
    0.234 (the untrained net: 1.34 times) and a mask IoU of 0.87, 0.83, 0.83, 0.87 (untrained 0.24, 0.11,
    0.0): bounds 0.85 times and 0.65, in about 70 s."""
    run = tmp_path / "run"
    # the chain itself, under the mild policy the figures were measured with (sim2real's strong colour list and
    # new backgrounds are measured on real photos: docs/pose-and-study.md)
    train(tiny_dataset_320, run, epochs=150, seed=0, device="cpu", progress=False, estimator="gdr", batch=4, lr=3e-3,
          augment="basic")
    state = torch.load(run / "model.pt", weights_only=True)["model"]
    err, const, iou = _gdr_maps_on_training_crops(tiny_dataset_320, state, run / "coords")
    torch.manual_seed(0)
    err0, _, iou0 = _gdr_maps_on_training_crops(tiny_dataset_320, None, run / "coords")
    assert err < 0.85 * const < err0, (err, const, err0)
    assert iou > 0.65 > iou0, (iou, iou0)


def test_training_is_deterministic_and_resumes_after_sigkill(tiny_dataset_320, tmp_path):
    """A checkpoint is written after every epoch, so the run is killed after its first and resumes for
    39 more (40 epochs: the weight average spans the last 4 steps)."""
    ref = train(tiny_dataset_320, tmp_path / "ref", epochs=40, seed=3, device="cpu", progress=False, ema=0.1)
    run = tmp_path / "killed"
    cmd = [sys.executable, "-m", "datagen.cli", "train", str(tiny_dataset_320), "--out", str(run), "--epochs", "40",
           "--seed", "3", "--device", "cpu", "--no-progress", "--ema", "0.1"]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 120
    while time.time() < deadline and p.poll() is None and not (run / "checkpoint.pt").exists():
        time.sleep(0.01)
    if p.poll() is None:
        os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    assert (run / "checkpoint.pt").exists() and not (run / "run.json").exists(), "killed before it finished"
    killed_s = torch.load(run / "checkpoint.pt", weights_only=True)["seconds"]
    again = train(tiny_dataset_320, run, epochs=40, seed=3, device="cpu", progress=False, ema=0.1)
    assert again["loss_history"] == ref["loss_history"]
    # the training time counts the killed run's epochs too (what the study's cost model reads)
    assert 0 < killed_s < again["seconds"], (killed_s, again["seconds"])
    # model.pt is the weight average (--ema), resumed with the checkpoint: the same tensors
    a, b = (torch.load(r / "model.pt", weights_only=True)["model"] for r in (tmp_path / "ref", run))
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    last = torch.load(tmp_path / "ref" / "checkpoint.pt", weights_only=True)["model"]
    assert not all(torch.equal(a[k], last[k]) for k in a)  # the average, not the last step's weights


def test_fine_tuning_and_mismatched_runs(tiny_dataset_320, tiny_dataset, tmp_path):
    base = tmp_path / "base"
    train(tiny_dataset_320, base, epochs=2, seed=0, device="cpu", progress=False)
    datagen("train", tiny_dataset_320, "--out", tmp_path / "ft", "--epochs", "1", "--init", base, "--no-progress")
    assert json.loads((tmp_path / "ft" / "run.json").read_text())["config"]["init"] == str(base)
    # by default (--ema 0) model.pt is the last step's weights, and the config that of runs made before
    # the average existed; a finished run is not retrained with another --ema
    cfg = json.loads((base / "run.json").read_text())["config"]
    m, c = (torch.load(base / f, weights_only=True)["model"] for f in ("model.pt", "checkpoint.pt"))
    assert "ema" not in cfg and all(torch.equal(m[k], c[k]) for k in m)
    p = datagen("train", tiny_dataset_320, "--out", base, "--epochs", "2", "--ema", "0.2", check=False)
    assert p.returncode == 2 and "holds a run trained otherwise" in p.stderr and "ema: None -> 0.2" in p.stderr
    # a run folder from a different dataset: the objects' ids or diameters differ
    other = tmp_path / "other"
    shutil.copytree(tiny_dataset, other)
    info = json.loads((other / "models" / "models_info.json").read_text())
    info["1"]["diameter"] += 50
    (other / "models" / "models_info.json").write_text(json.dumps(info))
    p = datagen("predict", base, "--dataset", other, "--split", "train_pbr", "--out", tmp_path / "x.csv", check=False)
    assert p.returncode != 0 and "trained on a different dataset" in p.stderr and "Traceback" not in p.stderr
    # a training dataset without images
    noimg = tmp_path / "noimg"
    shutil.copytree(tiny_dataset, noimg, ignore=shutil.ignore_patterns("rgb"))
    p = datagen("train", noimg, "--out", tmp_path / "r2", "--epochs", "1", check=False)
    assert p.returncode == 2 and "does not validate" in p.stderr and "rgb: image 000000 missing" in p.stderr


def _foreign_layout(src, dst, ids: dict[int, int]):
    """src's test split as another BOP dataset would lay it out: other object ids, jpg images, no
    names.json, and an instance of an object the study does not know (left out of the real-test view)."""
    import cv2
    (dst / "models").mkdir(parents=True)
    info = json.loads((src / "models" / "models_info.json").read_text())
    for o, n in ids.items():
        shutil.copy(src / "models" / f"obj_{o:06d}.ply", dst / "models" / f"obj_{n:06d}.ply")
    foreign = {str(n): info[str(o)] for o, n in ids.items()}
    foreign["99"] = dict(info["1"], diameter=info["1"]["diameter"] * 4, size_x=info["1"]["size_x"] * 4)
    (dst / "models" / "models_info.json").write_text(json.dumps(foreign))
    shutil.copy(src / "camera.json", dst / "camera.json")
    for sd in sorted(p for p in (src / "test").iterdir() if p.name.isdigit()):
        out = dst / "test" / sd.name
        (out / "rgb").mkdir(parents=True)
        for png in sorted((sd / "rgb").glob("*.png")):
            cv2.imwrite(str(out / "rgb" / f"{png.stem}.jpg"), cv2.imread(str(png)), [cv2.IMWRITE_JPEG_QUALITY, 95])
        gt = json.loads((sd / "scene_gt.json").read_text())
        gi = json.loads((sd / "scene_gt_info.json").read_text())
        for k in gt:
            gt[k] = [dict(g, obj_id=ids[g["obj_id"]]) for g in gt[k]] + [dict(gt[k][0], obj_id=99)]
            gi[k] = gi[k] + [gi[k][0]]
        (out / "scene_gt.json").write_text(json.dumps(gt))
        (out / "scene_gt_info.json").write_text(json.dumps(gi))
        shutil.copy(sd / "scene_camera.json", out / "scene_camera.json")
    targets = json.loads((src / "test_targets_bop19.json").read_text())
    (dst / "test_targets_bop19.json").write_text(json.dumps([dict(t, obj_id=ids[t["obj_id"]]) for t in targets]))
    return dst


def test_tiny_study_end_to_end(tmp_path):
    out = tmp_path / "study"
    # --prepare-only (make bench-pose's first step): the datasets and no report; the full run resumes from them
    rem = ("--compare-remover", "fsr")  # III again, by fsr (the default before), beside the learned remover's III
    p = datagen("study", TINY, "--out", out, "--scale", "tiny", "--device", "cpu", "--no-progress", "--prepare-only",
                *rem)
    assert f"I: {out / 'variants' / 'I'}" in p.stdout and not (out / "report.md").exists(), p.stdout[-2000:]
    assert f"III-fsr: {out / 'variants-fsr' / 'III'}" in p.stdout, p.stdout[-2000:]
    assert json.loads((out / "render-fsr" / "inpaint.json").read_text())["train_pbr/rgb_inpaint"]["backend"] == "fsr"
    assert json.loads((out / "render" / "inpaint.json").read_text())["train_pbr/rgb_inpaint"]["backend"] == "learned"
    datagen("validate", out / "variants-fsr" / "III")
    assert not (out / "runs").exists()
    datagen("validate", out / "variants" / "I")
    p = datagen("study", TINY, "--out", out, "--scale", "tiny", "--device", "cpu", "--no-progress", *rem)
    if (os.cpu_count() or 1) >= 2:  # two models at a time on a CPU, one thread each
        assert "2 at a time" in p.stdout, p.stdout[-2000:]
    report = (out / "report.md").read_text()
    summary = json.loads((out / "study.json").read_text())
    for v in ("I", "II", "III", "III-fsr", "IV", "V", "VI", "VII"):
        row = [ln for ln in report.splitlines() if ln.startswith(f"| {v} |")]
        assert row, v
        cells = [c.strip() for c in row[0].split("|")[3:6]]
        assert all(c != "-" and float(c.split()[0]) >= 0 for c in cells), row
    assert (out / "figure5_auc_adds_vs_sigma_t.png").is_file() and (out / "figure6_adds_vs_sigma_t.png").is_file()
    assert (out / "curves_markerless_test.png").is_file() and (out / "curves_marker_test.png").is_file()
    # every ordering of the paper with a paired CI and a verdict
    orderings = {(c["a"], c["relation"], c["b"]): c for c in summary["comparisons"]}
    for key in [("I", ">", "II"), ("III", ">", "II"), ("IV", ">", "II"), ("V", ">", "II"), ("IV", ">", "V"),
                ("III", "~", "I"), ("VII", ">", "VI"), ("I", ">", "noiseR2.5t0"), ("I", ">", "noiseR0t4"),
                ("III-fsr", ">", "III"), ("III-fsr", "~", "I")]:
        c = orderings[key]
        assert c["add_s"]["lo"] <= c["add_s"]["diff"] <= c["add_s"]["hi"] and 0 <= c["mcnemar_p"] <= 1
        assert c["verdict"] in ("holds", "reversed", "not separable at this scale", "differs") or \
            c["verdict"].startswith("holds (within"), c
        row = [ln for ln in report.splitlines() if ln.startswith(f"| {key[0]} {key[1]} {key[2]} |")]
        assert row and c["verdict"] in row[0], key
        # both metrics' verdicts, and what scale would decide each (power rows for both metrics)
        assert c["add_s"]["verdict"] == c["verdict"] and c["auc_add_s"]["verdict"] in row[0], (key, row[0])
        for m, label in (("add_s", "ADD-(S)"), ("auc_add_s", "AUC of ADD-(S)")):
            pw = c[m]["power"]
            assert pw["instances"] == c["instances"] and pw["se"] >= 0 and pw["var_instances"] >= 0, pw
            assert any(ln.startswith(f"| {key[0]} {key[1]} {key[2]} | {label} | ") for ln in row[1:]), (key, m)
            # the cheapest deciding scale, costed with the study's own step times, decides it if one exists
            found = c[m]["cheapest"]
            assert found is None or (found["seconds"] > 0 and found["instances"] >= 2 and found["seeds"] >= 1 and sum(
                Components(**(pw.get("plan") or pw["components"])).parts(found["instances"], found["seeds"], found["seeds"]))
                <= pw["target"] + 1e-9), (key, m, found)
    cost = summary["cost_model"]
    assert cost["instance_s"] > 0 and cost["seed_s"] > 0 and cost["models_per_seed"] >= 1, cost
    # training's wall time: the step's, or the models' own over the models trained at once, if larger
    own = sum(x for v in summary["train_seconds"].values() for x in v) / cost["jobs"]
    assert cost["train_s"] == pytest.approx(max(summary["step_seconds"]["train"], own), abs=0.1), (cost, own)
    assert "cheapest scale that decides it (this machine)" in report
    # every number is reproduced from the saved CSV: by the `datagen evaluate` command for a markerless
    # and a marker-split result, by the function it calls for the others (one process less each)
    for label, rows in summary["results"].items():
        for r in rows:
            if label in ("I", "VI"):
                datagen("evaluate", "--dataset", r["dataset"], "--split", r["split"], "--results", r["csv"], "--out",
                        tmp_path / label)
                res = json.loads((tmp_path / f"{label}.json").read_text())["overall"]
            else:
                res = evaluate_files(r["dataset"], r["split"], r["csv"])["overall"]
            for k in ("auc_adds", "auc_add_s", "add_s"):
                assert res[k] == pytest.approx(r[k]), (label, k)
    # an external trainer's CSV (GDR-Net style: unpadded ids, per-image time) goes in the report beside ours;
    # every finished step is reused, so the rerun only evaluates it
    test = out / "variants" / "I" / "test"
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    for sd in sorted(p for p in test.iterdir() if p.name.isdigit()):
        for k, insts in json.loads((sd / "scene_gt.json").read_text()).items():
            for g in insts:
                t = [g["cam_t_m2c"][0] + 1.0] + g["cam_t_m2c"][1:]
                rows.append(f"{int(sd.name)},{k},{g['obj_id']},0.9,{' '.join(map(str, g['cam_R_m2c']))},"
                            f"{' '.join(map(str, t))},0.05")
    csv = tmp_path / "gdrn-iter0_I-test.csv"
    csv.write_text("\n".join(rows) + "\n")
    model_mtime = (out / "runs" / "I" / "seed0" / "model.pt").stat().st_mtime_ns
    first = summary["step_seconds"]
    datagen("study", TINY, "--out", out, "--scale", "tiny", "--device", "cpu", "--no-progress",
            "--external", f"gdrnet:I={csv}", *rem)
    assert (out / "runs" / "I" / "seed0" / "model.pt").stat().st_mtime_ns == model_mtime
    again = json.loads((out / "study.json").read_text())["step_seconds"]  # the rerun's time adds to the first's
    assert again["train"] >= first["train"] > 0 and again["render train"] >= first["render train"] > 0, (first, again)
    ext = [ln for ln in (out / "report.md").read_text().splitlines() if ln.startswith("| gdrnet | I |")]
    assert ext and "100.0" in ext[0] and "1.00" in ext[0], ext
    # a real test split in a foreign layout (other ids, jpg, an object the study does not know) adds its tables
    real = _foreign_layout(out / "variants" / "I", tmp_path / "foreign", {1: 7, 2: 3})
    datagen("study", TINY, "--out", out, "--scale", "tiny", "--device", "cpu", "--no-progress",
            "--real-test", f"{real}:test", *rem)
    summary = json.loads((out / "study.json").read_text())
    rt = summary["real_tests"][0]
    assert rt["matched"] == {"3": 2, "7": 1} and (out / "runs" / "I" / "seed0" / "model.pt").stat().st_mtime_ns == model_mtime
    mine = summary["results"]["I"][0]
    n_test = len(per_instance_errors([(mine["dataset"], "test", mine["csv"])])[0])
    assert rt["instances"] == len(per_instance_errors([(rt["view"], "test", rt["results"]["I"][0]["csv"])])[0]) == n_test
    report = (out / "report.md").read_text()
    sec = report[report.index(f"## Real test images: {real}:test"):]
    for v in ("I", "II", "III", "IV", "V"):
        assert any(ln.startswith(f"| {v} | ") for ln in sec.splitlines()), v
    assert any(ln.startswith("| I > II | ") for ln in sec.splitlines()) and "seeds per variant to decide" in sec
    assert {(c["a"], c["b"]) for c in rt["comparisons"]} >= {("I", "II"), ("III", "II"), ("III", "I")}
    shutil.rmtree(real / "models")
    shutil.copytree(ROOT / "objects" / "models", real / "models")  # other objects under the same ids: no match
    for f in (real / "models").glob("names.json"):
        f.unlink()
    info = json.loads((real / "models" / "models_info.json").read_text())
    (real / "models" / "models_info.json").write_text(json.dumps({k: dict(v, diameter=v["diameter"] * 3)
                                                                  for k, v in info.items()}))
    p = datagen("study", TINY, "--out", tmp_path / "r2", "--scale", "tiny", "--no-progress", "--real-test", str(real),
                check=False)
    assert p.returncode == 2 and "none of its objects is one the study trained on" in p.stderr, p.stderr[-2000:]
    assert not (tmp_path / "r2").exists() or not any((tmp_path / "r2").iterdir()), "refused after it began"
    p = datagen("study", TINY, "--out", out, "--scale", "tiny", "--no-progress", "--external", "gdrnet=x.csv",
                check=False)
    assert p.returncode != 0 and "TRAINER:VARIANT=RESULTS.csv" in p.stderr
    p = datagen("study", TINY, "--out", tmp_path / "j0", "--scale", "tiny", "--jobs", "0", check=False)
    assert p.returncode == 2 and "--jobs must be >= 1" in p.stderr and not (tmp_path / "j0").exists(), p.stderr
    p = datagen("study", TINY, "--out", tmp_path / "sc", "--scale", "large", check=False)
    assert p.returncode == 2 and "'medium'" in p.stderr and not (tmp_path / "sc").exists(), p.stderr


def test_medium_scale_is_the_small_study_with_more_seeds():
    """docs/pose-and-study.md's promise: `--scale medium` on a small study's folder reuses its render, variants and
    models (same data settings) and trains only the seeds it lacks, V's included."""
    from datagen.study import SCALES
    small, medium = ({k: v for k, v in SCALES[s].items() if k not in ("seeds", "one_seed")} for s in ("small", "medium"))
    assert medium == small
    assert SCALES["medium"]["seeds"] > SCALES["small"]["seeds"] and not SCALES["medium"]["one_seed"]
