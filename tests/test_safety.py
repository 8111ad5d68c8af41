"""Nothing lost, nothing stale, nothing executed: bad names, concurrent writers, planted pickles,
reruns with other options, broken inputs, Ctrl-C and killed runs, on real tiny renders."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
import yaml

from datagen.bop.validate import validate
from datagen.errors import DatagenError
from datagen.guard import read_record
from datagen.inpaint import driver
from datagen.inpaint.driver import inpaint_dataset
from datagen.markers import stage as mask_stage
from datagen.markers.stage import make_masks
from datagen.variants import build_variants

from conftest import ROOT, TINY, TINY_ARGS, datagen, small_disk
from helpers import scenes

pytestmark = pytest.mark.slow


def _digest(root: Path) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file() and not p.name.startswith(".")}


def _fails(p, *needles, rc=2):
    assert p.returncode == rc and "Traceback" not in p.stderr, (p.returncode, p.stderr)
    for n in needles:
        assert n in p.stderr, (n, p.stderr)


@pytest.fixture
def ds(tiny_dataset, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(tiny_dataset, dst)
    return dst


def _popen(*args):
    """The command in a process group of its own, as a shell runs it (Ctrl-C goes to the group)."""
    return subprocess.Popen([sys.executable, "-m", "datagen.cli", *map(str, args)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ, PYTHONUNBUFFERED="1"), start_new_session=True)


def _wait_for(cond, p, timeout=120):
    t0 = time.time()
    while time.time() - t0 < timeout and p.poll() is None and not cond():
        time.sleep(0.02)
    assert cond(), "the condition never held while the process ran"


# ----------------------------------------------------------------------------- names and output folders

def test_output_names_are_plain_folder_names_and_nothing_is_deleted(ds):
    make_masks(ds, progress=False)
    (scenes(ds)[0] / "notes").mkdir()
    (scenes(ds)[0] / "notes" / "mine.txt").write_text("keep")
    before = _digest(ds)
    for name, needle in (("..", "plain folder name"), (".", "plain folder name"), ("a/b", "plain folder name"),
                         ("rgb", "input folder"), ("rgb_marker", "input folder"), ("depth", "input folder"),
                         ("mask_visib", "input folder"), ("notes", "was not written by `datagen inpaint`")):
        _fails(datagen("inpaint", ds, "--name", name, "--no-progress", check=False), needle)
    _fails(datagen("masks", ds, "--variant", "../x", "--no-progress", check=False), "plain folder name")
    assert _digest(ds) == before, "a refused command changed nothing"


def test_output_folder_arguments(ds, tmp_path):
    f = tmp_path / "a_file"
    f.write_text("x")
    for args in (("render", TINY, "--out", f), ("variants", ds, "--out", f),
                 ("perturb", ds, "--out", f, "--sigma-r", "1", "--sigma-t", "1"),
                 ("export", ds, "--for", "gdrnet", "--out", f), ("train", ds, "--out", f),
                 ("fidelity", ds, "--out", f), ("study", TINY, "--out", f)):
        _fails(datagen(*args, check=False), "existing file")
    assert f.read_text() == "x"
    before = _digest(ds)
    _fails(datagen("train", ds, "--out", ds, "--epochs", "1", "--no-progress", check=False), "inside the input")
    _fails(datagen("train", ds, "--out", ds / "run", "--epochs", "1", "--no-progress", check=False),
           "inside the input")
    _fails(datagen("variants", ds, "--out", ds.parent, check=False), "contains the input")
    assert _digest(ds) == before and not (ds / "run").exists()


def test_a_binary_recipe_is_a_message(tmp_path):
    r = tmp_path / "r.yaml"
    r.write_bytes(bytes(range(256)) * 4)
    _fails(datagen("render", r, "--out", tmp_path / "o", check=False), "not a text file")


# ----------------------------------------------------------------------------- one writer per folder

def test_a_second_render_into_the_same_folder_waits_its_turn(tmp_path):
    out = tmp_path / "ds"
    first = _popen("render", TINY, "--out", out, *TINY_ARGS, "--samples", "64")
    _wait_for(lambda: any((out / "train_pbr").glob(".tmp_*")) if (out / "train_pbr").is_dir() else False, first)
    tmp = next((out / "train_pbr").glob(".tmp_*"))
    second = datagen("render", TINY, "--out", out, *TINY_ARGS, "--samples", "64", check=False)
    _fails(second, "is being written by process", str(first.pid))
    assert tmp.exists() or (out / "train_pbr" / tmp.name.split("_")[1]).exists(), "the first run's scene was left alone"
    assert first.wait(timeout=300) == 0, first.stderr.read()
    assert validate(out).ok
    assert datagen("render", TINY, "--out", out, *TINY_ARGS, "--samples", "64").returncode == 0  # lock released


def test_stale_temporaries_are_removed_only_without_a_writer(ds, tmp_path):
    sd = scenes(ds)[0]
    stale = [ds / "train_pbr" / ".tmp_000009_4242", sd / ".mask_marker_d4.tmp_4242", sd / ".rgb_inpaint.tmp_4242"]
    for p in stale:
        p.mkdir()
        (p / "000000.png").write_bytes(b"half")
    # another process holds the dataset's lock: nothing is touched, the command says who holds it
    holder = subprocess.Popen([sys.executable, "-c", "import fcntl,sys,time; f=open(sys.argv[1],'a'); "
                               "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)",
                               str(ds / ".datagen.lock")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        for args in (("masks", ds), ("inpaint", ds), ("render", TINY, "--out", ds, *TINY_ARGS)):
            _fails(datagen(*args, "--no-progress", check=False), "is being written by")
        assert all(p.exists() for p in stale)
    finally:
        holder.kill()
        holder.wait()
    datagen("render", TINY, "--out", ds, *TINY_ARGS)
    datagen("masks", ds, "--no-progress")
    datagen("inpaint", ds, "--no-progress")
    assert not any(p.exists() for p in stale)
    out = tmp_path / "V"
    (out / ".IV.tmp_4242").mkdir(parents=True)
    build_variants(ds, out, variants=["I"], progress=False)
    assert not (out / ".IV.tmp_4242").exists()


def test_an_incomplete_scene_folder_is_rendered_again(ds):
    sd = scenes(ds)[1]
    ref = _digest(sd)
    (sd / "scene_timings.json").unlink()  # as a folder renamed into place half-written would be
    (sd / "rgb" / "000001.png").unlink()
    datagen("render", TINY, "--out", ds, *TINY_ARGS)
    new = _digest(sd)
    assert new.keys() == ref.keys()
    assert all(new[f] == ref[f] for f in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"))
    assert validate(ds).ok


# ----------------------------------------------------------------------------- no pickle code execution

class _Evil:
    """Unpickling this creates a file: what a planted checkpoint could do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_planted_pickles_are_refused_without_running(ds, tmp_path):
    run = tmp_path / "run"
    datagen("train", ds, "--out", run, "--epochs", "1", "--no-progress")
    witness = tmp_path / "pwned"
    torch.save({"model": _Evil(witness), "obj_ids": [1, 2]}, run / "model.pt")
    _fails(datagen("predict", run, "--dataset", ds, "--split", "train_pbr", "--out", tmp_path / "r.csv", check=False),
           "model.pt", "not a datagen model")
    _fails(datagen("train", ds, "--out", tmp_path / "ft", "--epochs", "1", "--init", run, "--no-progress",
                   check=False), "model.pt", "not a datagen model")
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    torch.save({"model": _Evil(witness), "config": {}}, fresh / "checkpoint.pt")
    _fails(datagen("train", ds, "--out", fresh, "--epochs", "1", "--no-progress", check=False),
           "checkpoint.pt", "not a datagen model")
    assert not witness.exists(), "no planted code ran"


# ----------------------------------------------------------------------------- reruns with other options

def test_variants_rerun_with_other_options_or_source_is_refused(ds, tiny_dataset_again, tmp_path):
    out = tmp_path / "V"
    datagen("variants", ds, "--out", out, "--variants", "I,V", "--no-progress")
    before = _digest(out)
    assert datagen("variants", ds, "--out", out, "--variants", "I,V", "--no-progress").returncode == 0
    _fails(datagen("variants", ds, "--out", out, "--variants", "I,V", "--mix", "0.2", "--no-progress", check=False),
           "V/V", "mix: 0.5 -> 0.2", "delete")
    _fails(datagen("variants", tiny_dataset_again, "--out", out, "--variants", "I", "--no-progress", check=False),
           "V/I", "source")
    # the render changed since (an image rewritten): the variant is stale
    img = scenes(ds)[0] / "rgb" / "000000.png"
    img.write_bytes(img.read_bytes())
    _fails(datagen("variants", ds, "--out", out, "--variants", "I", "--no-progress", check=False), "changed since")
    assert _digest(out) == before
    noisy = tmp_path / "N"
    datagen("perturb", out / "I", "--out", noisy, "--sigma-r", "1", "--sigma-t", "1")
    _fails(datagen("perturb", out / "I", "--out", noisy, "--sigma-r", "2", "--sigma-t", "1", check=False),
           "sigma_r_deg: 1.0 -> 2.0")


def _interrupt_after(monkeypatch, module, name, calls_allowed):
    """Ctrl-C as the function is called for the (calls_allowed + 1)-th time."""
    real, calls = getattr(module, name), []

    def limited(*a, **kw):
        if len(calls) >= calls_allowed:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*a, **kw)
    monkeypatch.setattr(module, name, limited)


def _fresh_iii(ds, tmp_path, **masks):
    """Masks and inpainting from scratch on a clean copy: what III must hold."""
    clean = tmp_path / "clean"
    shutil.copytree(ds, clean, ignore=shutil.ignore_patterns("mask_marker_proj", "mask_marker_d*", "rgb_inpaint",
                                                             "masks.json", "inpaint.json"))
    make_masks(clean, progress=False, **masks)
    inpaint_dataset(clean, progress=False)
    return {sd.name: _digest(sd / "rgb_inpaint") for sd in scenes(clean)}


def test_interrupted_masks_rerun_with_other_options_never_mix(ds, tmp_path, monkeypatch):
    make_masks(ds, progress=False)
    inpaint_dataset(ds, progress=False)
    with monkeypatch.context() as m:
        _interrupt_after(m, mask_stage, "_write_scene_masks", 1)
        with pytest.raises(KeyboardInterrupt):
            make_masks(ds, element="square", progress=False)  # scene 0 square, scene 1 still cross
    with pytest.raises(DatagenError, match="incomplete"):
        inpaint_dataset(ds, progress=False)
    out = tmp_path / "V"
    build_variants(ds, out, variants=["III"], progress=False)
    want = _fresh_iii(ds, tmp_path)
    got = {sd.name: _digest(sd / "rgb") for sd in scenes(out / "III")}
    assert got == want, "III holds exactly a from-scratch run: no scene from the interrupted settings"
    rec = json.loads((ds / "masks.json").read_text())["train_pbr/marker"]
    assert rec["complete"] and rec["element"] == "cross"


def test_interrupted_inpaint_rerun_with_another_backend_never_mix(ds, tmp_path, monkeypatch):
    make_masks(ds, progress=False)
    inpaint_dataset(ds, progress=False)
    with monkeypatch.context() as m:
        _interrupt_after(m, driver, "run_passes", 2)  # the two images of scene 0, then Ctrl-C
        with pytest.raises(KeyboardInterrupt):  # one image thread: scene 0's images come first on any machine
            inpaint_dataset(ds, backend="telea", progress=False, threads=1)
    assert read_record(scenes(ds)[0] / "rgb_inpaint")["options"]["backend"] == "telea"
    rec = inpaint_dataset(ds, backend=driver.DEFAULT_BACKEND, progress=False)  # back: only telea's scene is redone
    assert rec["complete"] and rec["scenes_made"] == 1 and "note" not in rec
    for sd in scenes(ds):
        assert read_record(sd / "rgb_inpaint")["options"]["backend"] == driver.DEFAULT_BACKEND
    assert {sd.name: _digest(sd / "rgb_inpaint") for sd in scenes(ds)} == _fresh_iii(ds, tmp_path)
    # and the same command again does nothing, with or without the backend named
    assert inpaint_dataset(ds, backend=driver.DEFAULT_BACKEND, progress=False)["scenes_made"] == 0
    assert inpaint_dataset(ds, progress=False)["scenes_made"] == 0


def test_a_folder_made_with_the_old_default_is_kept_by_a_rerun_without_options(ds):
    """fsr was the default before the learned remover: a rerun that names no backend resumes and keeps
    such a folder (and says so) instead of silently redoing it with the new default or refusing it."""
    make_masks(ds, progress=False)
    inpaint_dataset(ds, backend=driver.OLD_DEFAULT_BACKEND, progress=False)
    before = {sd.name: _digest(sd / "rgb_inpaint") for sd in scenes(ds)}
    p = datagen("inpaint", ds, "--no-progress")
    assert "0 scene(s) made" in p.stdout and f"made with {driver.OLD_DEFAULT_BACKEND} (feather), kept" in p.stderr
    assert f"--backend {driver.DEFAULT_BACKEND} to redo it" in p.stderr, p.stderr
    assert {sd.name: _digest(sd / "rgb_inpaint") for sd in scenes(ds)} == before
    for sd in scenes(ds):
        assert read_record(sd / "rgb_inpaint")["options"]["backend"] == driver.OLD_DEFAULT_BACKEND
    # variants: an OUT whose III the old default made is reused, not refused; naming the new default redoes it
    old = driver.OLD_DEFAULT_BACKEND
    datagen("variants", ds, "--out", ds.parent / "V", "--variants", "III", "--inpaint-backend", old, "--no-progress")
    made = _digest(ds.parent / "V" / "III")
    p = datagen("variants", ds, "--out", ds.parent / "V", "--variants", "III", "--no-progress")
    assert f"made with {old} (feather), kept" in p.stderr and _digest(ds.parent / "V" / "III") == made, p.stderr
    _fails(datagen("variants", ds, "--out", ds.parent / "V", "--variants", "III", "--inpaint-backend",
                   driver.DEFAULT_BACKEND, "--no-progress", check=False), f"inpaint.backend: '{old}' -> 'learned'")


# ----------------------------------------------------------------------------- validated before written

def test_resolution_zero_writes_nothing_and_a_failed_first_scene_binds_nothing(tmp_path):
    out = tmp_path / "ds"
    _fails(datagen("render", TINY, "--out", out, "--resolution", "0x0", check=False), "--resolution 0x0", "8..8192")
    assert not out.exists()
    bad = tmp_path / "bad.yaml"
    body = yaml.safe_load(TINY.read_text())
    body["cameras"].update({"elevation_deg": [-80, -70], "max_tries": 2})  # always under the floor
    bad.write_text(yaml.safe_dump(body))
    _fails(datagen("render", bad, "--out", out, *TINY_ARGS, check=False), "no camera met the constraints")
    datagen("render", TINY, "--out", out, *TINY_ARGS)  # the corrected command is not "a different recipe"
    assert validate(out).ok


# ----------------------------------------------------------------------------- broken inputs are caught

def test_validate_checks_every_image_folder_and_variants_refuse(ds, tmp_path):
    sd0, sd1 = scenes(ds)
    (sd0 / "depth" / "000001.png").unlink()
    marker = sd0 / "rgb_marker" / "000000.png"
    marker.write_bytes(marker.read_bytes()[:300])
    (sd1 / "scene_camera.json").unlink()
    problems = "\n".join(validate(ds).problems)
    assert f"{sd0 / 'depth'}: image 000001 missing" in problems
    assert f"{marker}: unreadable or truncated" in problems
    assert f"{sd1 / 'scene_camera.json'}: missing" in problems
    p = datagen("variants", ds, "--out", tmp_path / "V", "--no-progress", check=False)
    _fails(p, "does not validate", "depth: image 000001 missing", "rgb_marker/000000.png")
    assert not (tmp_path / "V").exists()
    _fails(datagen("export", ds, "--for", "gdrnet", "--out", tmp_path / "E", check=False), "does not validate")
    assert not (tmp_path / "E").exists()


def test_a_non_finite_pose_or_loss_stops_training(ds, tmp_path):
    from datagen.pose.train import train
    gt_file = scenes(ds)[0] / "scene_gt.json"
    gt = json.loads(gt_file.read_text())
    gt["0"][0]["cam_t_m2c"][2] = float("nan")
    gt_file.write_text(json.dumps(gt))
    p = datagen("train", ds, "--out", tmp_path / "run", "--epochs", "1", "--no-progress", check=False)
    _fails(p, "does not validate", "cam_t_m2c")
    assert not (tmp_path / "run" / "model.pt").exists()
    gt["0"][0]["cam_t_m2c"][2] = 500.0
    gt_file.write_text(json.dumps(gt))
    (gt_file.parent / ".content.datagen.json").unlink()  # an edited copy is the user's (docs/validate-and-reruns.md)
    with pytest.raises(DatagenError, match="the loss is (nan|inf)"):
        train(ds, tmp_path / "run2", epochs=20, lr=1e30, device="cpu", progress=False)
    assert not (tmp_path / "run2" / "model.pt").exists()


# ----------------------------------------------------------------------------- Ctrl-C

# docs/validate-and-reruns.md: Ctrl-C ends any command, with its workers and trainings, within 3 s. Measured on 2
# cores shared with 4 other engineers (load average 15-22), 4-5 runs each: render 0.16-0.30 s, render --workers 2 0.27-0.50 s,
# train 0.11-0.24 s, study training (--jobs 2) 0.17-0.46 s. The slowest path, a main thread stuck in C outside
# `interrupt.hard()`, is cut at interrupt.GRACE_S = 2 s; so 3 s holds with a margin on any machine, while
# waiting for a scene or an epoch to finish (what Ctrl-C did before: 15-118 s) fails it.
CTRL_C_S = 3.0
ONE_LINE = "interrupted; completed work is kept, re-run the same command to resume"


def _ctrl_c(p, when):
    """Ctrl-C as a terminal sends it (to the whole process group: the command and its workers)."""
    _wait_for(when, p, timeout=600)
    t0 = time.time()
    os.killpg(p.pid, signal.SIGINT)
    rc = p.wait(timeout=60)
    dt = time.time() - t0
    print(f"Ctrl-C to exit: {dt:.2f} s")  # pytest -s shows the measured times
    _no_process_left(p)
    return rc, dt, p.stderr.read()


def _said_one_line(err):
    lines = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("INFO", "WARNING"))]
    assert lines == [ONE_LINE], err


def _no_process_left(p, within_s=2.0):
    """No worker outlives the command (multiprocessing's resource tracker ends when it sees the
    parent gone: within_s allows for that on a loaded machine)."""
    t0 = time.time()
    while True:
        ps = subprocess.run(["ps", "-o", "pid=,stat=,args=", "-g", str(p.pid)], capture_output=True, text=True).stdout
        alive = [ln for ln in ps.splitlines() if ln.split()[1][0] != "Z"]
        if not alive or time.time() - t0 > within_s:
            break
        time.sleep(0.05)
    assert not alive, f"processes of the interrupted command still run:\n{ps}"


def test_ctrl_c_during_a_cycles_render_stops_at_once_and_resumes(tmp_path):
    out = tmp_path / "ds"
    args = ("render", TINY, "--out", out, "--scenes", "1", "--views", "1", "--resolution", "320x240", "--samples",
            "96", "--no-progress")
    p = _popen(*args)
    rc, dt, err = _ctrl_c(p, lambda: any((out / "train_pbr").glob(".tmp_*/rgb/*.png"))
                          if (out / "train_pbr").is_dir() else False)
    assert rc == 130 and dt < CTRL_C_S, (rc, dt, err)
    _said_one_line(err)
    assert not list((out / "train_pbr").glob(".tmp_*")), "this run's temporary scene was removed"
    datagen(*args)
    assert validate(out).ok


def test_ctrl_c_during_a_render_with_workers_stops_them_all(tmp_path):
    """Two workers, each inside a Cycles render: the parent waits on them in a lock, where a
    KeyboardInterrupt never arrives (it took until the next scene finished, 15-120 s)."""
    out = tmp_path / "ds"
    args = ("render", TINY, "--out", out, "--scenes", "2", "--views", "1", "--resolution", "320x240", "--samples",
            "96", "--workers", "2", "--no-progress")
    p = _popen(*args)
    rc, dt, err = _ctrl_c(p, lambda: len(list((out / "train_pbr").glob(".tmp_*/rgb/*.png"))) >= 1
                          if (out / "train_pbr").is_dir() else False)
    assert rc == 130 and dt < CTRL_C_S, (rc, dt, err)
    _said_one_line(err)
    assert not list((out / "train_pbr").glob(".tmp_*")), "the workers' temporary scenes were removed"
    datagen(*args)
    assert validate(out).ok


def test_ctrl_c_during_training_stops_with_one_line_and_resumes(ds, tmp_path):
    run = tmp_path / "run"
    args = ("train", ds, "--out", run, "--epochs", "400", "--device", "cpu", "--no-progress")
    p = _popen(*args)
    rc, dt, err = _ctrl_c(p, lambda: (run / "checkpoint.pt").exists())
    assert rc == 130 and dt < CTRL_C_S, (rc, dt, err)
    assert err.strip().splitlines()[-1] == ONE_LINE
    assert "Traceback" not in err
    c = torch.load(run / "checkpoint.pt", weights_only=True)
    assert 0 < c["epoch"] < 400


def test_ctrl_c_during_a_studys_training_stops_every_training(tmp_path):
    """Two trainings at once in worker processes (--jobs 2), the parent waiting on them."""
    out = tmp_path / "study"
    p = _popen("study", TINY, "--out", out, "--scale", "tiny", "--device", "cpu", "--jobs", "2", "--no-progress")
    rc, dt, err = _ctrl_c(p, lambda: any((out / "runs").glob("*/seed0/checkpoint.pt")))
    assert rc == 130 and dt < CTRL_C_S, (rc, dt, err)
    _said_one_line(err)
    for ck in (out / "runs").glob("*/seed0/checkpoint.pt"):  # renamed into place whole: they resume
        assert 0 < torch.load(ck, weights_only=True)["epoch"] <= 4


# ----------------------------------------------------------------------------- the environment fails

def test_full_disk_during_inpaint_is_a_message(ds, tmp_path):
    with small_disk(tmp_path / "small", "4m") as mnt:
        small = mnt / "ds"
        shutil.copytree(ds, small, ignore=shutil.ignore_patterns("rgb_markeraug", "depth_markeraug", "mask_markeraug*",
                                                                 "contact_sheet*", "models"))
        datagen("masks", small, "--no-progress")
        filler = mnt / "filler"
        free = shutil.disk_usage(mnt).free
        filler.write_bytes(b"\0" * max(0, free - 20_000))
        p = datagen("inpaint", small, "--no-progress", check=False)
        _fails(p, "No space left on device", "rerun the same command")
        filler.unlink()
        assert not list(small.glob("train_pbr/*/.rgb_inpaint.tmp_*")), "no half folder left behind"
        datagen("inpaint", small, "--no-progress")
        assert all((sd / "rgb_inpaint" / "000001.png").is_file() for sd in scenes(small))


# ----------------------------------------------------------------------------- inputs that cannot be scored or read

def _gt_results(ds: Path, path: Path, tamper=None) -> Path:
    """A results CSV holding the split's own labels (a perfect estimate); `tamper(R)` changes the last row's R."""
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    for sd in scenes(ds):
        for k, insts in json.loads((sd / "scene_gt.json").read_text()).items():
            for g in insts:
                rows.append([int(sd.name), int(k), g["obj_id"], np.array(g["cam_R_m2c"]), g["cam_t_m2c"]])
    if tamper is not None:
        rows[-1][3] = tamper(rows[-1][3])
    text = [rows[0]] + [f"{s},{i},{o},1.0,{' '.join(map(str, R.ravel()))},{' '.join(map(str, t))},0.1"
                        for s, i, o, R, t in rows[1:]]
    path.write_text("\n".join(text) + "\n")
    return path


def test_evaluate_refuses_what_it_cannot_score_with_file_entry_and_fix(ds, tmp_path):
    ev = ("evaluate", "--dataset", ds, "--split", "train_pbr", "--results")
    good = _gt_results(ds, tmp_path / "good.csv")
    assert "| all |" in datagen(*ev, good).stdout
    # a results row whose R is no rotation (scaled 1.2): it used to be scored
    bad = _gt_results(ds, tmp_path / "scaled.csv", lambda R: 1.2 * R)
    n = len(bad.read_text().splitlines())
    _fails(datagen(*ev, bad, check=False), f"{bad}: line {n}:", "is not a rotation", "orthonormalise")
    # a label whose obj_id has no model: it used to be a KeyError
    gt_file = scenes(ds)[0] / "scene_gt.json"
    original = gt_file.read_text()
    gt = json.loads(original)
    gt["0"][0]["obj_id"] = 99
    gt_file.write_text(json.dumps(gt))
    _fails(datagen(*ev, good, check=False), f"{gt_file}: image 0 instance 0: obj_id 99 has no model",
           "obj_000099.ply")
    # a label whose R is a reflection
    gt = json.loads(original)
    gt["0"][0]["cam_R_m2c"] = (-np.array(gt["0"][0]["cam_R_m2c"])).tolist()
    gt_file.write_text(json.dumps(gt))
    _fails(datagen(*ev, good, check=False), f"{gt_file}: image 0 instance 0: cam_R_m2c is not a rotation, a reflection")
    gt_file.write_text(original)
    # a models_info.json entry without a usable diameter
    info_file = ds / "models" / "models_info.json"
    info_text = info_file.read_text()
    info = json.loads(info_text)
    info["1"]["diameter"] = "big"
    info_file.write_text(json.dumps(info))
    _fails(datagen(*ev, good, check=False), f"{info_file}: entry '1': needs an obj_id key and a positive 'diameter'")
    info_file.write_text(info_text)
    # a model with a NaN vertex: it used to be a ValueError from trimesh deep in point sampling
    from datagen.ply import read_ply, write_ply
    ply = ds / "models" / "obj_000001.ply"
    mesh = read_ply(ply)
    mesh.vertices[3] = [np.nan, 0.0, 0.0]
    write_ply(ply, mesh)
    _fails(datagen(*ev, good, check=False), f"{ply}: vertex 3 is [nan, 0.0, 0.0]", "fix or remove")
    assert any(f"{ply}: vertex 3" in p for p in validate(ds).problems)


def test_oversized_inputs_are_refused_before_parsing(ds, tmp_path):
    """Sparse files (no disk used) and a real 80 MB markers file of 10^7 positions, the tester's case that
    ran for minutes: each is refused from its size. 30 s covers the CLI's imports on a loaded machine;
    parsing the markers file alone takes longer than that."""
    gt_file = scenes(ds)[0] / "scene_gt.json"
    original = gt_file.read_bytes()
    with open(gt_file, "r+b") as f:
        f.truncate(300 << 20)
    t0 = time.perf_counter()
    _fails(datagen("evaluate", "--dataset", ds, "--split", "train_pbr", "--results", tmp_path / "x.csv",
                   check=False), f"{gt_file}: 300.0 MiB, larger than any JSON file")
    assert time.perf_counter() - t0 < 30
    assert any(f"{gt_file}: 300.0 MiB" in p for p in validate(ds).problems)
    gt_file.write_bytes(original)
    markers = tmp_path / "markers.json"
    markers.write_bytes(b'{"frame": "object", "objects": {"1": [' + b"[0,0,0]," * (10**7 - 1) + b"[0,0,0]]}}")
    t0 = time.perf_counter()
    _fails(datagen("masks", ds, "--markers", markers, "--variant", "user", "--no-progress", check=False),
           f"{markers}: 76.3 MiB, larger than any markers (--markers) file")
    assert time.perf_counter() - t0 < 30
    markers.write_text(json.dumps({"frame": "object", "objects": {"1": [[0, 0, 0]] * 1001}}))
    _fails(datagen("masks", ds, "--markers", markers, "--variant", "user", "--no-progress", check=False),
           "field 'objects.1'", "at most 1000")
    assert not list(scenes(ds)[0].glob("mask_user*")), "nothing was written"


# ----------------------------------------------------------------------------- weight files that are not ours

def test_weight_files_torch_loads_but_we_did_not_write_are_named(ds, tmp_path):
    """Each planted file in a copy of the run of its own, so the cases (about 6 s each: a process that
    imports torch) run two at a time."""
    from concurrent.futures import ThreadPoolExecutor

    from datagen.pose.gdr import GDRNet
    from datagen.pose.model import PoseNet
    run = tmp_path / "run"
    datagen("train", ds, "--out", run, "--epochs", "1", "--no-progress")
    real_model, real_ckpt = torch.load(run / "model.pt", weights_only=True), torch.load(run / "checkpoint.pt",
                                                                                         weights_only=True)
    other_net = PoseNet(7).state_dict()

    def planted_run(i, name, obj, finished=True):
        r = tmp_path / f"run{i}"
        shutil.copytree(run, r)
        if not finished:  # an unfinished run: checkpoint only
            (r / "run.json").unlink()
            (r / "model.pt").unlink()
        torch.save(obj, r / name)
        return r

    def model_case(i, planted, needle):
        r = planted_run(i, "model.pt", planted)
        _fails(datagen("predict", r, "--dataset", ds, "--split", "train_pbr", "--out", tmp_path / f"r{i}.csv",
                       check=False), f"{r / 'model.pt'}: ", needle, "retrain")
        _fails(datagen("train", ds, "--out", tmp_path / f"ft{i}", "--epochs", "1", "--init", r, "--no-progress",
                       check=False), f"{r / 'model.pt'}: ", needle, "--init")
        assert not (tmp_path / f"ft{i}" / "model.pt").exists()

    def checkpoint_case(i, planted, needle):  # resume: an unfinished run whose checkpoint is not ours
        r = planted_run(i, "checkpoint.pt", planted, finished=False)
        _fails(datagen("train", ds, "--out", r, "--epochs", "1", "--no-progress", check=False),
               f"{r / 'checkpoint.pt'}: ", needle, "delete it")
        assert not (r / "model.pt").exists()

    models = [([1, 2], "holds a list, not a datagen model"),
              ({}, "'model', 'obj_ids', 'config' missing"),
              (real_model["model"], "'model', 'obj_ids', 'config' missing"),  # a bare state dict
              ({**real_model, "model": other_net}, "weights of another network"),
              ({**real_model, "model": GDRNet(5).state_dict()}, "has shape [")]  # 5 objects, not 2
    ckpts = [([1, 2], "holds a list"), ({}, "not a datagen checkpoint"),
             ({**real_ckpt, "model": other_net}, "weights of another network"),
             ({**real_ckpt, "opt": {"state": {}, "param_groups": []}}, "optimiser, schedule"),
             ({**real_ckpt, "epoch": 7}, "epoch 7 with 1 losses")]
    with ThreadPoolExecutor(2) as pool:
        jobs = [pool.submit(model_case, i, *c) for i, c in enumerate(models)]
        jobs += [pool.submit(checkpoint_case, len(models) + i, *c) for i, c in enumerate(ckpts)]
        for j in jobs:
            j.result()
    r = planted_run(99, "checkpoint.pt", real_ckpt, finished=False)
    datagen("train", ds, "--out", r, "--epochs", "1", "--no-progress")  # the real checkpoint resumes: the
    assert (r / "model.pt").is_file()                                   # checks refuse only what is not ours


def test_full_disk_during_training_is_a_message_and_leaves_no_temporary(ds, tmp_path):
    """128 MiB holds a gdr run (11 MB model, 33 MB checkpoint, written beside the old one); the filler
    leaves 20 kB, less than any checkpoint. It used to be a RuntimeError with checkpoint.pt.tmp left."""
    with small_disk(tmp_path / "small", "128m") as mnt:
        run = mnt / "run"
        train = ("train", ds, "--out", run, "--epochs", "2", "--coords-cache", tmp_path / "coords", "--no-progress")
        run.mkdir()
        filler = mnt / "filler"
        filler.write_bytes(b"\0" * max(0, shutil.disk_usage(mnt).free - 20_000))
        p = datagen(*train, check=False)
        _fails(p, "No space left on device", "rerun the same command")
        assert not [q for q in run.rglob("*") if q.name.endswith(".tmp")], "no temporary file left behind"
        assert not (run / "model.pt").exists() and not (run / "run.json").exists()
        filler.unlink()
        datagen(*train)
        assert torch.load(run / "model.pt", weights_only=True)["obj_ids"]


# ----------------------------------------------------------------------------- a refused run changes nothing

def _state(root: Path) -> dict:
    """Every file under root, hidden ones (records, locks) included, by content, and every folder."""
    return {str(p.relative_to(root)): hashlib.md5(p.read_bytes()).hexdigest() if p.is_file() else "dir"
            for p in sorted(root.rglob("*"))}


@pytest.fixture(scope="module")
def built(tiny_dataset, tmp_path_factory):
    """A render with every derived output beside it, each made once: what the refused runs below must
    leave exactly as it is."""
    root = tmp_path_factory.mktemp("built")
    r = root / "R"
    shutil.copytree(tiny_dataset, r)
    (scenes(r)[0] / "notes").mkdir()  # a user's folders inside the render
    (scenes(r)[0] / "notes" / "mine.txt").write_text("keep")
    (scenes(r)[0] / "mask_markeraug_d4").mkdir()
    (scenes(r)[0] / "mask_markeraug_d4" / "mine.txt").write_text("keep")
    datagen("variants", r, "--out", root / "V", "--variants", "I,III", "--no-progress")
    datagen("perturb", root / "V/I", "--out", root / "N", "--sigma-r", "1", "--sigma-t", "1")
    datagen("perturb", root / "V/I", "--out", root / "G/noiseR5t8", "--sigma-r", "1", "--sigma-t", "1")
    datagen("export", root / "V/I", "--for", "gdrnet", "--out", root / "E", "--no-progress")
    datagen("train", root / "V/I", "--out", root / "RUN", "--epochs", "1", "--device", "cpu", "--no-progress")
    (root / "x.csv").write_text("scene_id,im_id,obj_id,score,R,t,time\n")
    return root


REFUSED = {  # command: (arguments, with {root} for the fixture's folder; what the message must say)
    "masks: a mask folder that is not its own": (["masks", "{root}/R", "--variant", "markeraug"],
                                                 "was not written by `datagen masks`"),
    "inpaint: --name a folder that is not its own": (["inpaint", "{root}/R", "--name", "notes"],
                                                     "was not written by `datagen inpaint`"),
    "inpaint: --name a BOP split": (["inpaint", "{root}/R", "--name", "train_pbr"], "BOP split"),
    "variants: III with another backend (#24)": (["variants", "{root}/R", "--out", "{root}/V", "--variants", "I,III",
                                                  "--inpaint-backend", "telea"], "inpaint.backend: 'learned' -> 'telea'"),
    "variants: III with a second pass the remover has not": (["variants", "{root}/R", "--out", "{root}/V",
                                                               "--variants", "III", "--inpaint-mode", "8x"],
                                                              "the learned remover takes M0, M4 and M8 in one pass"),
    "perturb: other sigmas": (["perturb", "{root}/V/I", "--out", "{root}/N", "--sigma-r", "2", "--sigma-t", "1"],
                              "sigma_r_deg: 1.0 -> 2.0"),
    "perturb: a grid with one point made otherwise": (["perturb", "{root}/V/I", "--out", "{root}/G", "--grid"],
                                                      "noiseR5t8: exists, but it was made with other options"),
    "export: for another trainer": (["export", "{root}/V/I", "--for", "zebrapose", "--out", "{root}/E"],
                                    "exists and is not an export"),
    "capture: into a render": (["capture", "{root}/none", "--images", "{root}/none", "--markers", "{root}/none",
                                "--transform", "{root}/none", "--out", "{root}/R"], "was not written by `datagen capture`"),
    "train: other epochs": (["train", "{root}/V/I", "--out", "{root}/RUN", "--epochs", "2", "--device", "cpu"],
                            "holds a run trained otherwise"),
    "train: --init of another estimator": (["train", "{root}/V/I", "--out", "{root}/RUN2", "--init", "{root}/RUN",
                                            "--estimator", "regress", "--epochs", "1", "--device", "cpu"],
                                           "--init needs a run of the same --estimator"),
    "study: --external names no dataset": (["study", TINY, "--out", "{root}/S", "--external", "gdrnet:VIII={root}/x.csv"],
                                           "unknown variant 'VIII'"),
}


@pytest.mark.parametrize("case", list(REFUSED))
def test_a_refused_run_changes_nothing(built, case):
    """Issue 24: every command checks all it will do, refusals included, before its first write, so a refused
    run leaves every file (hidden records included) and folder of its inputs and outputs as they were."""
    args, needle = REFUSED[case]
    before = _state(built)
    quiet = [] if args[0] == "perturb" else ["--no-progress"]
    _fails(datagen(*(str(a).format(root=built) for a in args), *quiet, check=False), needle)
    assert _state(built) == before


def test_after_a_refused_variants_run_the_first_command_still_runs(built):
    """The issue's sequence: the refusal above no longer rewrites III's inpainted images, so the original
    command still finds its variants current (it was refused for good before)."""
    before = _state(built)
    _fails(datagen("variants", built / "R", "--out", built / "V", "--variants", "I,III", "--inpaint-backend",
                   "telea", "--no-progress", check=False), "delete")
    p = datagen("variants", built / "R", "--out", built / "V", "--variants", "I,III", "--no-progress")
    assert p.returncode == 0 and _state(built) == before


@pytest.mark.parametrize("name", ["train_pbr", "test", "val", "models", "models_eval", "camera", "gray",
                                  "000001", "scene_gt"])
def test_inpaint_names_of_bop_splits_and_folders_are_refused(built, name):
    """`--name train_pbr` nested a split inside a scene: every BOP split or folder name is refused (exit 2)."""
    before = _state(built)
    _fails(datagen("inpaint", built / "R", "--name", name, "--no-progress", check=False), f"'{name}'", "BOP split")
    assert _state(built) == before


# ----------------------------------------------------------------------------- edits never travel through links

def _shared(root: Path) -> list[Path]:
    return [p for p in root.rglob("*") if p.is_file() and p.stat().st_nlink > 1]


def test_shared_files_are_read_only_on_every_name(built):
    """Derived datasets hardlink the render's files: each such inode has no write bit, so neither name can
    be written in place (an atomic replace, which datagen uses, breaks the link instead)."""
    for d in ("R", "V/I", "V/III", "N", "G/noiseR5t8", "E"):
        shared = _shared(built / d)
        assert shared, d
        writable = [p for p in shared if p.stat().st_mode & 0o222]
        assert not writable, writable[:5]


def test_the_owner_of_a_shared_file_cannot_write_it_in_place(built):
    """What the read-only bits do: the file's owner (not root, which ignores them) cannot open a shared
    file for writing. The inode is lent to user nobody for the test, through a third link in a folder
    nobody may enter (same inode, same mode); with its write bit back the same open succeeds."""
    if os.geteuid() != 0:
        pytest.skip("needs root to act as another user")
    src = built / "V/I/train_pbr/000000/rgb/000000.png"
    st = src.stat()
    pub = Path(tempfile.mkdtemp())
    sh = ["/bin/sh", "-c", 'exec 3<>"$0"', str(pub / "x.png")]  # open read-write, no truncation
    try:
        os.chmod(pub, 0o755)
        os.link(src, pub / "x.png")
        os.chown(pub / "x.png", 65534, 65534)
        p = subprocess.run(sh, preexec_fn=lambda: os.setuid(65534), capture_output=True, text=True)
        assert p.returncode != 0 and "Permission denied" in p.stderr, p.stderr
        os.chmod(pub / "x.png", st.st_mode | 0o200)
        p = subprocess.run(sh, preexec_fn=lambda: os.setuid(65534), capture_output=True, text=True)
        assert p.returncode == 0, p.stderr
    finally:
        os.chown(src, st.st_uid, st.st_gid)
        os.chmod(src, st.st_mode)
        shutil.rmtree(pub)


def test_an_edit_in_place_is_found_by_validate_on_both_sides(tiny_dataset, tmp_path):
    """Issue 24: saving over V/I's rgb in place (root ignores the read-only bits) changed the render and
    `validate` passed on both; now each side's content record names the edited file."""
    r = tmp_path / "R"
    shutil.copytree(tiny_dataset, r)
    datagen("variants", r, "--out", tmp_path / "V", "--variants", "I", "--no-progress")
    assert validate(r).ok and validate(tmp_path / "V/I").ok
    img = tmp_path / "V/I/train_pbr/000000/rgb/000000.png"
    a = cv2.imread(str(img))
    a[0, 0] = 255 - a[0, 0]  # one pixel changed: still a valid image of the right size
    with open(img, "wb") as f:  # saved over in place, as an image editor does: the inode is kept
        f.write(cv2.imencode(".png", a)[1].tobytes())
    assert img.stat().st_ino == (r / "train_pbr/000000/rgb/000000.png").stat().st_ino
    for root, rel in ((r, "train_pbr/000000/rgb/000000.png"), (tmp_path / "V/I", "train_pbr/000000/rgb/000000.png")):
        problems = "\n".join(validate(root).problems)
        assert f"{root / rel}: content differs" in problems, problems
    _fails(datagen("variants", r, "--out", tmp_path / "V2", "--variants", "I", "--no-progress", check=False),
           "does not validate", "content differs")
    assert not (tmp_path / "V2").exists()


# ----------------------------------------------------------------------------- a full disk names the output

@pytest.mark.parametrize("command", ["variants", "perturb"])
def test_a_full_disk_names_the_output_being_written(ds, tmp_path, command):
    """Issue 24: the copy onto a full disk (another filesystem: no hardlinks) was reported under its
    source's name. 300 kB holds less than one tiny variant (about 0.5 MB), so the copy fails."""
    with small_disk(tmp_path / "small", "300k") as mnt:
        out = mnt / "out"
        args = (["variants", ds, "--out", out, "--variants", "I", "--no-progress"] if command == "variants" else
                ["perturb", ds, "--out", out, "--sigma-r", "1", "--sigma-t", "1"])
        p = datagen(*args, check=False)
        _fails(p, "No space left on device", f"error: {mnt}/")
        assert str(ds) + "/" not in p.stderr.split("No space")[0], p.stderr
        assert not any(mnt.rglob("*.tmp_*")) and not out.exists(), list(mnt.rglob("*"))


def test_ctrl_c_while_the_command_starts_says_one_line(tmp_path):
    """The `datagen` command (its entry point, as the console script calls it) routes Ctrl-C before it
    loads numpy, OpenCV and the rest: a Ctrl-C sent while they load (seen in /proc: numpy's extension is
    mapped, the import under way) ends with the one line and status 130, not an import traceback. The
    command asked for would print its help and exit 0 had the Ctrl-C come after."""
    code = "import sys; from datagen.entry import main; sys.argv[0] = 'datagen'; sys.exit(main())"
    p = subprocess.Popen([sys.executable, "-c", code, "render", "--help"], cwd=ROOT, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, start_new_session=True)
    maps = Path(f"/proc/{p.pid}/maps")

    def importing():
        try:
            return "_multiarray_umath" in maps.read_text()
        except OSError:
            return False
    rc, dt, err = _ctrl_c(p, importing)
    assert rc == 130 and dt < CTRL_C_S, (rc, dt, err)
    assert "Traceback" not in err
    _said_one_line(err)
