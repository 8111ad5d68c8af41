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
import time
from pathlib import Path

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
        with pytest.raises(KeyboardInterrupt):
            inpaint_dataset(ds, backend="telea", progress=False)
    assert read_record(scenes(ds)[0] / "rgb_inpaint")["options"]["backend"] == "telea"
    rec = inpaint_dataset(ds, progress=False)  # back to the default: only the scene made with telea is redone
    assert rec["complete"] and rec["scenes_made"] == 1
    for sd in scenes(ds):
        assert read_record(sd / "rgb_inpaint")["options"]["backend"] == "fsr"
    assert {sd.name: _digest(sd / "rgb_inpaint") for sd in scenes(ds)} == _fresh_iii(ds, tmp_path)
    # and the same command again does nothing
    assert inpaint_dataset(ds, progress=False)["scenes_made"] == 0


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
    with pytest.raises(DatagenError, match="the loss is (nan|inf)"):
        train(ds, tmp_path / "run2", epochs=20, lr=1e30, device="cpu", progress=False)
    assert not (tmp_path / "run2" / "model.pt").exists()


# ----------------------------------------------------------------------------- Ctrl-C

# README: Ctrl-C ends any command, with its workers and trainings, within 3 s. Measured on 2 cores shared with
# 4 other engineers (load average 15-22), 4-5 runs each: render 0.16-0.30 s, render --workers 2 0.27-0.50 s,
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
