"""The learned marker remover: trained for a few steps on a tiny real render, run through the driver."""
from __future__ import annotations

import json
import os
import pickle
import shutil

import cv2
import numpy as np
import pytest
import torch

from datagen.inpaint.fidelity import fidelity_report
from datagen.inpaint.learned import load_remover
from datagen.inpaint.remover_train import train_remover

from conftest import datagen
from helpers import far_from, read_mask, real_style, scenes, upscaled

pytestmark = pytest.mark.slow
REACH = 12  # px the tiny model may change beyond M8 (markers are 3-5 px in radius at 320x240)
TINY_TRAINING = ["--steps", "60", "--batch", "8", "--crop", "32", "--reach", str(REACH), "--threads", "1"]


@pytest.fixture(scope="module")
def tiny_remover(tiny_dataset_320, tmp_path_factory):
    model = tmp_path_factory.mktemp("remover") / "tiny.pt"
    datagen("train-remover", tiny_dataset_320, "--out", model, *TINY_TRAINING, "--no-progress")
    return model


_far = far_from


def test_a_few_training_steps_lower_the_error_against_the_twin(tiny_dataset_320, tiny_remover, tmp_path):
    """Sixty steps on the tiny render's own pairs: inside M8 and in the marker-influence region the output
    is closer to the markerless twin than the marker image is (measured +2.6 dB in M8, +3.0 dB in the
    influence region). Most of that is the net's base, a Telea fill of M0 (the residual head starts at
    zero): on this tiny render training adds little beyond it (check crops: +0.02 dB over the base at 60
    steps, +0.07 dB at 300, recorded as check_crops_psnr_guess), so this shows the trained remover runs
    end to end and improves on the marker image, not that training beats its base."""
    rep = fidelity_report(tiny_dataset_320, tmp_path / "fid", backends=("learned",), remover=str(tiny_remover))
    s = rep["summary"]
    for region in ("m8", "influence"):
        assert s["learned/joint"][region]["psnr"] > s["raw"][region]["psnr"], region
    assert rep["seconds_per_image"]["learned"]["joint"] > 0
    notes = load_remover(tiny_remover, "cpu")[2]
    assert notes["check_crops_psnr_model"] > notes["check_crops_psnr_raw"]


def test_a_pasted_marker_is_one_marker_of_the_donor_and_joins_m0(tiny_dataset_320):
    """The paste augmentation on markerless crops: what lands is one marker (one 4-connected part of M0, no
    larger than the donor's largest marker at the largest scale), M0 grows by exactly it, nothing beyond
    its one-pixel rim changes (the twin stays the exact target elsewhere), and it is brighter than the
    surface it covers where the donor's markers are brighter than theirs (the renders' white spheres)."""
    from datagen.inpaint.remover_train import _affine, _paste_marker, load_pairs
    from datagen.markers.masks import dilate
    pairs = load_pairs(tiny_dataset_320, "train_pbr", ["marker"])
    largest = max(int(cv2.connectedComponentsWithStats(p.m0.astype(np.uint8), connectivity=4)[2][1:, 4].max())
                  for p in pairs)
    rng, pasted, brighter = np.random.default_rng(0), 0, 0
    for i in range(40):
        p, donor = pairs[i % len(pairs)], pairs[(i + 1) % len(pairs)]
        a = cv2.warpAffine(p.plain, _affine(p.centres[0], 1.0, 0.0, False, 32), (32, 32))
        before, m0 = a.copy(), np.zeros((32, 32), bool)
        _paste_marker(a, m0, donor, rng, 32)
        if not m0.any():
            continue
        pasted += 1
        assert cv2.connectedComponents(m0.astype(np.uint8), connectivity=4)[0] == 2
        assert m0.sum() <= largest * 1.6 ** 2 + 8
        assert not ((a != before).any(-1) & ~dilate(m0, 1, "square")).any()
        brighter += a[m0].mean() > before[m0].mean()
    assert pasted >= 20
    assert brighter >= 0.5 * pasted  # measured 21 of 34


def test_training_is_deterministic_given_the_seed(tiny_dataset_320, tmp_path):
    """The same seed gives the same weights, another seed others, and crop workers do not change them."""
    a, b, c = tmp_path / "a.pt", tmp_path / "b.pt", tmp_path / "c.pt"
    for out, seed in ((a, 3), (b, 3), (c, 4)):
        train_remover(tiny_dataset_320, out, steps=4, batch=4, crop=32, seed=seed, device="cpu", threads=1,
                      progress=False)
    sa, sb, sc = (torch.load(p, weights_only=True)["state_dict"] for p in (a, b, c))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)
    # crops drawn by two spawned worker processes ahead of the network: the same weights, bit for bit
    d = tmp_path / "d.pt"
    p = datagen("train-remover", tiny_dataset_320, "--out", d, "--steps", "4", "--batch", "4", "--crop", "32", "--seed",
                "3", "--device", "cpu", "--threads", "1", "--workers", "2", "--no-progress")
    used = min(2, len(os.sched_getaffinity(0)))  # at most a worker per core
    assert f"({used} crop worker(s))" in p.stdout
    notes = load_remover(d, "cpu")[2]
    sd = torch.load(d, weights_only=True)["state_dict"]
    assert all(torch.equal(sa[k], sd[k]) for k in sa) and notes["loader_workers"] == used
    _assert_exit_2(datagen("train-remover", tiny_dataset_320, "--out", tmp_path / "e.pt", "--workers", "many",
                           check=False), "--workers", "auto")
    from datagen.inpaint.remover_train import auto_loader_workers
    cores, cpu = os.cpu_count() or 1, torch.device("cpu")  # auto: on a CPU the cores torch's threads leave
    assert auto_loader_workers(cpu, 0) == 0 and auto_loader_workers(cpu, 1) == min(8, cores - 1)


def test_any_step_count_trains_workers_are_capped_and_a_render_being_written_is_not_read(tiny_dataset_320,
                                                                                            tmp_path):
    """20 steps (a warm-up of 5 % is one step, which torch's one-cycle schedule divides by) train; 64 crop
    workers on this machine's cores become one per core at most, said on stderr, with the same weights; and
    while a writer holds the dataset's lock (`datagen render` adding scenes), train-remover and train refuse
    to read it, naming the holder."""
    import fcntl

    from datagen.guard import LOCK
    from datagen.inpaint.remover_train import warmup_fraction
    assert all(warmup_fraction(n) * n > 1 and warmup_fraction(n) < 1 for n in range(2, 100))
    for steps in (1, 2, 20):
        train_remover(tiny_dataset_320, tmp_path / f"s{steps}.pt", steps=steps, batch=2, crop=32, device="cpu",
                      threads=1, progress=False)
    cores = len(os.sched_getaffinity(0))
    p = datagen("train-remover", tiny_dataset_320, "--out", tmp_path / "w.pt", "--steps", "2", "--batch", "2",
                "--crop", "32", "--device", "cpu", "--threads", "1", "--workers", "64", "--no-progress")
    assert f"64 asked, {min(64, cores)} used: {cores} core(s)" in p.stderr, p.stderr
    assert load_remover(tmp_path / "w.pt", "cpu")[2]["loader_workers"] == min(64, cores)
    w = torch.load(tmp_path / "w.pt", weights_only=True)["state_dict"]
    s2 = torch.load(tmp_path / "s2.pt", weights_only=True)["state_dict"]
    assert all(torch.equal(w[k], s2[k]) for k in w), max(float((w[k].float() - s2[k].float()).abs().max()) for k in w)
    lock = tiny_dataset_320 / LOCK
    fd = os.open(lock, os.O_RDWR | os.O_CREAT)
    try:
        os.write(fd, b"process 1 (datagen render)\n")
        fcntl.flock(fd, fcntl.LOCK_EX)
        for args in (["train-remover", tiny_dataset_320, "--out", tmp_path / "x.pt", "--steps", "2"],
                     ["train", tiny_dataset_320, "--out", tmp_path / "run", "--epochs", "1"]):
            p = datagen(*args, "--no-progress", check=False)
            assert p.returncode == 2 and "is being written by process 1 (datagen render)" in p.stderr, p.stderr
        assert not (tmp_path / "x.pt").exists() and not (tmp_path / "run").exists()
    finally:
        os.close(fd)
        lock.unlink()


def test_training_on_several_renders_with_other_widths(tiny_dataset_320, tmp_path):
    """Two renders give the pairs of both; `--widths` sizes the U-Net and travels in the model file,
    which then loads and runs; widths that are not four positive numbers exit 2 naming the flag."""
    one = train_remover(tiny_dataset_320, tmp_path / "one.pt", steps=1, batch=2, crop=32, device="cpu",
                        threads=1, progress=False)
    other = tmp_path / "other"
    shutil.copytree(tiny_dataset_320, other)
    out = tmp_path / "two.pt"
    p = datagen("train-remover", tiny_dataset_320, other, "--out", out, "--steps", "2", "--batch", "2", "--crop", "32",
                "--widths", "8,8,16,16", "--threads", "1", "--no-progress")
    notes = load_remover(out, "cpu")[2]
    assert notes["pairs"] == 2 * one["pairs"] and str(other) in notes["dataset"], (notes, p.stdout)
    net, cfg, _ = load_remover(out, "cpu")
    assert cfg["widths"] == [8, 8, 16, 16] and net.head.in_channels == 8
    assert sum(t.numel() for t in net.state_dict().values()) < sum(
        t.numel() for t in load_remover(tmp_path / "one.pt", "cpu")[0].state_dict().values())
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset_320, ds)
    datagen("inpaint", ds, "--backend", "learned", "--remover", out, "--device", "cpu", "--no-progress")
    assert list(ds.rglob("rgb_inpaint/*.png"))
    _assert_exit_2(datagen("train-remover", ds, "--out", tmp_path / "w.pt", "--widths", "8,8,16", check=False),
                   "--widths", "four")


def test_far_pixels_are_byte_identical_and_a_rerun_resumes(tiny_dataset_320, tiny_remover, tmp_path):
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset_320, ds)
    datagen("inpaint", ds, "--backend", "learned", "--remover", tiny_remover, "--name", "rgb_learned",
            "--device", "cpu", "--no-progress")
    rec = json.loads((ds / "inpaint.json").read_text())["train_pbr/rgb_learned"]
    assert rec["mode"] == "joint" and rec["masks"] == ["mask_marker_proj", "mask_marker_d4", "mask_marker_d8"]
    assert rec["options"]["regions"] == "mask_visib"  # version 2 and 3 models read the object masks
    assert rec["options"]["albedo"] == "models"  # and version 3 the models (the albedo prior)
    # a tiny render has few images: one process (auto_workers) of a thread per core, and the wall time
    # holds the model's loading
    from datagen.inpaint.driver import image_threads
    assert rec["workers"] == 1 and rec["threads"] == image_threads(1)
    assert rec["wall_seconds"] >= rec["seconds"] > 0
    changed_near = 0
    for sd in scenes(ds):
        for p in sorted((sd / "rgb_learned").iterdir()):
            out = cv2.imread(str(p))
            src = cv2.imread(str(sd / "rgb_marker" / p.name))
            m8 = read_mask(sd / "mask_marker_d8" / p.name)
            far = _far(m8, REACH)
            assert far.any() and np.array_equal(out[far], src[far]), p
            changed_near += int((out != src).any(-1).sum())
    assert changed_near > 0
    again = datagen("inpaint", ds, "--backend", "learned", "--remover", tiny_remover, "--name", "rgb_learned",
                    "--device", "cpu", "--no-progress")
    assert "0 scene(s) made" in again.stdout and "note" not in again.stderr
    other = tmp_path / "retrained.pt"  # another model file (as a newer datagen's shipped one): redone, and said
    shutil.copy(tiny_remover, other)
    redo = datagen("inpaint", ds, "--backend", "learned", "--remover", other, "--name", "rgb_learned",
                   "--device", "cpu", "--no-progress")
    assert f"{len(scenes(ds))} scene(s) made" in redo.stdout
    assert "made with other options (remover" in redo.stderr and "redone" in redo.stderr, redo.stderr
    # two worker processes of one thread, one scene each: the same bytes as one process of its threads
    assert len(scenes(ds)) >= 2
    par = datagen("inpaint", ds, "--backend", "learned", "--remover", tiny_remover, "--name", "rgb_learned2",
                  "--device", "cpu", "--workers", "2", "--no-progress")
    assert f"{len(scenes(ds))} scene(s) made" in par.stdout
    for sd in scenes(ds):
        names = sorted(p.name for p in (sd / "rgb_learned").iterdir())
        assert names == sorted(p.name for p in (sd / "rgb_learned2").iterdir())
        for n in names:
            assert (sd / "rgb_learned2" / n).read_bytes() == (sd / "rgb_learned" / n).read_bytes(), (sd, n)
    bad = datagen("inpaint", ds, "--backend", "learned", "--remover", tiny_remover, "--workers", "-1", check=False)
    _assert_exit_2(bad, "--workers")
    bad = datagen("inpaint", ds, "--backend", "learned", "--remover", tiny_remover, "--threads", "0", check=False)
    _assert_exit_2(bad, "--threads")


def test_auto_workers_start_a_process_per_two_cores_only_where_enough_images_pay_for_it(monkeypatch):
    """Each process removes images on one thread per core it has (image_threads)."""
    from datagen.inpaint import driver
    per = driver.IMAGES_PER_WORKER
    monkeypatch.setattr(driver.os, "cpu_count", lambda: 2)
    assert driver.auto_workers(scenes=50, images=10 * per) == 1  # one process's two threads fill 2 cores
    assert driver.image_threads(1) == 2 and driver.image_threads(2) == 1
    monkeypatch.setattr(driver.os, "cpu_count", lambda: 16)
    assert driver.auto_workers(scenes=4, images=20) == 1  # make render's 20 views: one process
    assert driver.auto_workers(scenes=4, images=2 * per) == 2
    assert driver.auto_workers(scenes=1, images=10 * per) == 1  # one scene is one process's job
    assert driver.auto_workers(scenes=50, images=100 * per) == 8  # a process per two cores
    assert driver.image_threads(8) == 2 and driver.image_threads(1) == driver.MAX_THREADS
    assert driver.auto_workers(scenes=0, images=0) == 1
    monkeypatch.setattr(driver.os, "cpu_count", lambda: None)
    assert driver.auto_workers(scenes=9, images=10 * per) == 1 and driver.image_threads(1) == 1


def test_a_failed_write_publishes_nothing_of_its_scene(tiny_dataset_320, tiny_remover, tmp_path, monkeypatch):
    """An image thread's error reaches the caller before its scene's folder is published; scenes finished
    before it are published whole (a rerun resumes them), and the record stays incomplete."""
    from datagen.errors import DatagenError
    from datagen.inpaint import driver
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset_320, ds)
    last = scenes(ds)[-1]
    doomed = sorted((last / "rgb_marker").iterdir())[-1].name

    def failing(path, img, **kw):
        if path.parent.parent == last and path.name == doomed:
            raise DatagenError(f"{path}: disk full")
        return real(path, img, **kw)
    real = driver.write_image_atomic
    monkeypatch.setattr(driver, "write_image_atomic", failing)
    with pytest.raises(DatagenError, match="disk full"):
        driver.inpaint_dataset(ds, backend="learned", remover=tiny_remover, device="cpu", progress=False)
    assert not (last / "rgb_inpaint").exists()
    for sd in scenes(ds):
        assert not list(sd.glob(".rgb_inpaint.tmp_*")), sd
        if (sd / "rgb_inpaint").exists():
            assert sorted(p.name for p in (sd / "rgb_inpaint").iterdir()) == sorted(
                p.name for p in (sd / "rgb_marker").iterdir()), sd
    assert not json.loads((ds / "inpaint.json").read_text())["train_pbr/rgb_inpaint"]["complete"]


def _assert_exit_2(p, *needles):
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr
    for n in needles:
        assert n in p.stderr, (n, p.stderr)


def test_bad_model_files_exit_2_naming_the_file(tiny_dataset_320, tiny_remover, tmp_path):
    good = torch.load(tiny_remover, weights_only=True)
    bad = {}
    bad["pickle.pt"] = lambda p: p.write_bytes(pickle.dumps({"format": "datagen-remover", "x": shutil.copy}))
    wrong = dict(good, state_dict=dict(good["state_dict"], **{"head.weight": torch.zeros(12, 5, 1, 1)}))
    bad["shape.pt"] = lambda p: torch.save(wrong, p)
    other = dict(good, config=dict(good["config"], inputs=["rgb", "m8"]))
    bad["inputs.pt"] = lambda p: torch.save(other, p)
    masks = dict(good, config=dict(good["config"], dilations=[9, 9]))
    bad["dilations.pt"] = lambda p: torch.save(masks, p)
    needles = {"pickle.pt": "not a weights-only model file", "shape.pt": "do not fit the network",
               "inputs.pt": "inputs ['rgb', 'm8']", "dilations.pt": "trained on masks dilated [9, 9]"}
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset_320, ds)
    for name, write in bad.items():
        f = tmp_path / name
        write(f)
        _assert_exit_2(datagen("inpaint", ds, "--backend", "learned", "--remover", f, "--name", "rgb_bad",
                               "--device", "cpu", check=False), str(f), needles[name])
        assert not list(ds.rglob("rgb_bad"))
    _assert_exit_2(datagen("inpaint", ds, "--backend", "learned", "--remover", tmp_path / "none.pt", check=False),
                   "none.pt", "not found")
    # train-remover never replaces a file that is not a remover
    _assert_exit_2(datagen("train-remover", ds, "--out", tmp_path / "pickle.pt", "--steps", "1", check=False),
                   "pickle.pt", "not a weights-only model file")


def test_learned_backend_on_a_real_style_capture(tiny_dataset_320, tiny_remover, tmp_path):
    """A capture laid out as docs/capture.md's 'Real captures laid out as BOP': rgb/ holds the marker images, a
    motion-capture markers file gives the positions; masks then the learned backend, end to end."""
    real, world = real_style(tiny_dataset_320, tmp_path)
    mfile = tmp_path / "mocap.json"
    mfile.write_text(json.dumps({"frame": "world", "radius": 6.0, "scenes": world}))
    datagen("masks", real, "--markers", mfile, "--no-progress")
    datagen("inpaint", real, "--backend", "learned", "--remover", tiny_remover, "--device", "cpu", "--no-progress")
    for sd in scenes(real):
        for p in sorted((sd / "rgb").iterdir()):
            out = cv2.imread(str(sd / "rgb_inpaint" / p.name))
            src = cv2.imread(str(p))
            far = _far(read_mask(sd / "mask_marker_d8" / p.name), REACH)
            assert out.shape == src.shape and np.array_equal(out[far], src[far])


def test_markers_larger_than_the_model_knows_are_removed_at_its_scale(tiny_dataset_320, tmp_path):
    """The shipped model records its training markers' median radius. The tiny render's markers (3-5 px)
    are within what it knows and run at scale 1; the render seen at 4x the resolution (a high-resolution
    capture, markers 4x larger) runs through `datagen inpaint` at the scale that brings them back to that
    radius, object regions and albedo prior included: closer to the twin inside M8 than the same model
    run at scale 1, far pixels byte-identical at both."""
    from datagen.inpaint.learned import DEFAULT_MODEL, LearnedRemover, marker_radius
    rem = LearnedRemover(device="cpu")
    known = rem.config["marker_radius_px"]
    assert 4.0 < known < 8.0, known  # the default recipe's markers at 640x480
    for sd in scenes(tiny_dataset_320):
        for p in sorted((sd / "mask_marker_proj").iterdir()):
            assert rem.scale(read_mask(p)) == 1.0, p
    up = upscaled(tiny_dataset_320, tmp_path / "x4", 4)
    datagen("masks", up, "--no-progress")
    blob = torch.load(DEFAULT_MODEL, weights_only=True)
    del blob["config"]["marker_radius_px"]  # as a model made before the radius was recorded: scale 1
    unscaled = tmp_path / "scale1.pt"
    torch.save(blob, unscaled)
    datagen("inpaint", up, "--backend", "learned", "--name", "rgb_scaled", "--device", "cpu", "--no-progress")
    datagen("inpaint", up, "--backend", "learned", "--remover", unscaled, "--name", "rgb_scale1", "--device", "cpu",
            "--no-progress")
    err, n = {"rgb_scaled": 0.0, "rgb_scale1": 0.0}, 0
    for sd in scenes(up):
        for p in sorted((sd / "rgb_marker").iterdir()):
            m0, m8 = read_mask(sd / "mask_marker_proj" / p.name), read_mask(sd / "mask_marker_d8" / p.name)
            if marker_radius(m0) is None:
                continue
            assert rem.scale(m0) == pytest.approx(known / marker_radius(m0)) and rem.scale(m0) < 1
            marked, plain = cv2.imread(str(p)), cv2.imread(str(sd / "rgb" / p.name)).astype(float)
            far = _far(m8, rem.config["reach"])
            for k in err:
                out = cv2.imread(str(sd / k / p.name))
                assert np.array_equal(out[far], marked[far]), (k, p)
                err[k] += float(((out[m8] - plain[m8]) ** 2).sum())
            n += int(m8.sum())
    assert n
    gain = 10 * np.log10(err["rgb_scale1"] / err["rgb_scaled"])
    assert gain > 0.25, gain  # measured +0.65 dB with the shipped model


def test_variant_iii_with_the_shipped_default_remover(tiny_dataset_320, tmp_path):
    """`variants --inpaint-backend learned` builds III with the default model (datagen/inpaint/weights/,
    made by `make remover` at 640x480; here it only has to run and keep far pixels)."""
    from datagen.inpaint.learned import DEFAULT_MODEL
    src = tmp_path / "render"
    shutil.copytree(tiny_dataset_320, src)
    datagen("variants", src, "--out", tmp_path / "v", "--variants", "III", "--inpaint-backend", "learned",
            "--no-progress")
    man = json.loads((tmp_path / "v" / "III" / "manifest.json").read_text())
    assert man["inpaint"]["backend"] == "learned" and man["inpaint"]["mode"] == "joint"
    assert man["inpaint"]["remover"] == str(DEFAULT_MODEL)
    reach = load_remover(DEFAULT_MODEL, "cpu")[1]["reach"]
    for sd in scenes(src):
        for p in sorted((sd / "rgb_marker").iterdir()):
            out = cv2.imread(str(tmp_path / "v" / "III" / "train_pbr" / sd.name / "rgb" / p.name))
            far = _far(read_mask(sd / "mask_marker_d8" / p.name), reach)
            assert np.array_equal(out[far], cv2.imread(str(p))[far])


def test_a_killed_training_resumes_to_the_same_weights(tiny_dataset_320, tmp_path, monkeypatch):
    """A training killed after a checkpoint resumes from it and ends with the weights of an unbroken one;
    the checkpoint is gone once the model is written; a rerun with other settings is refused, naming them."""
    import datagen.inpaint.remover_train as rt
    from datagen.errors import DatagenError
    monkeypatch.setattr(rt, "CHECKPOINT_EVERY", 2)
    kw = dict(steps=6, batch=2, crop=32, seed=5, device="cpu", threads=1, progress=False)
    rt.train_remover(tiny_dataset_320, tmp_path / "whole.pt", **kw)
    batch, calls = rt._batch, []

    def dies_at_step_4(*a, **k):  # call 1 draws the check crops, call 2 + s the crops of step s
        calls.append(1)
        if len(calls) == 6:
            raise KeyboardInterrupt
        return batch(*a, **k)
    monkeypatch.setattr(rt, "_batch", dies_at_step_4)
    out = tmp_path / "resumed.pt"
    with pytest.raises(KeyboardInterrupt):
        rt.train_remover(tiny_dataset_320, out, **kw)
    ckpt = tmp_path / ".resumed.pt.ckpt"
    assert not out.exists() and torch.load(ckpt, weights_only=True)["step"] == 4
    monkeypatch.setattr(rt, "_batch", batch)
    with pytest.raises(DatagenError, match=r"other settings \(lr\)"):
        rt.train_remover(tiny_dataset_320, out, **dict(kw, lr=5e-4))
    notes = rt.train_remover(tiny_dataset_320, out, **kw)
    a, b = (torch.load(p, weights_only=True)["state_dict"] for p in (tmp_path / "whole.pt", out))
    assert all(torch.equal(a[k], b[k]) for k in a)
    assert not ckpt.exists() and len(notes["loss_every_50_steps"]) == 1


def test_the_first_guess_keeps_a_silhouette_through_the_hole():
    """A hole across an object's edge: given the regions, each side is filled from its own pixels (the
    edge runs on, straight); plain Telea, what the guess is without regions, smears both colours across."""
    from datagen.inpaint.learned import object_edges, region_guess
    img = np.zeros((48, 48, 3), np.uint8)
    img[:, :24] = (200, 40, 40)
    img[:, 24:] = (30, 60, 180)
    regions = np.zeros((48, 48), np.uint16)
    regions[:, :24] = 1
    hole = np.zeros((48, 48), bool)
    hole[16:32, 14:34] = True
    marked = img.copy()
    marked[hole] = 255
    guess = region_guess(marked, hole, regions)
    assert np.abs(guess[hole].astype(int) - img[hole]).max() <= 4  # Telea jitters by a few levels
    plain = region_guess(marked, hole, None)
    assert np.abs(plain[hole].astype(int) - img[hole]).max() > 40
    e = object_edges(regions, regions.shape)
    assert e[:, 23:25].all() and e.sum() == 2 * 48
    assert not object_edges(None, (48, 48)).any()


def _albedo_images(ds):
    """(image, instances, K, regions) of every view of a render, for the albedo prior's tests."""
    from datagen.inpaint.backends import read_regions
    for sd in scenes(ds):
        gt = json.loads((sd / "scene_gt.json").read_text())
        cams = json.loads((sd / "scene_camera.json").read_text())
        for k in sorted(gt, key=int):
            img = cv2.cvtColor(cv2.imread(str(sd / "rgb" / f"{int(k):06d}.png")), cv2.COLOR_BGR2RGB)
            yield img, gt[k], np.reshape(cams[k]["cam_K"], (3, 3)), read_regions(sd, int(k), len(gt[k]))


def test_the_albedo_prior_lies_on_the_rendered_objects(tiny_dataset_320):
    """The textured teabox and the vertex-coloured can, cast at their label poses: the albedo is known on
    every visible pixel of theirs and nowhere else, and it follows the render's colours (the best channel's
    correlation over the object's pixels, measured 0.59-0.88 for both; the teabox's texture read upside
    down, the v axis flipped, 0.03-0.17)."""
    from datagen.inpaint.albedo import AlbedoModels, albedo_map, srgb_to_linear
    models = AlbedoModels(tiny_dataset_320 / "models")
    checked = 0
    for img, inst, K, regions in _albedo_images(tiny_dataset_320):
        everywhere = np.ones(img.shape[:2], bool)
        alb, valid = albedo_map(models, inst, K, regions, everywhere, margin=0)
        targets = np.zeros_like(valid)
        for j, g in enumerate(inst):
            own = regions == j + 1
            if models.get(g["obj_id"]) is None or own.sum() < 100:
                continue
            targets |= own
            x, y = srgb_to_linear(alb[own & valid]), srgb_to_linear(img[own & valid])
            assert (own & valid).sum() >= 0.99 * own.sum(), g["obj_id"]
            r = max(np.corrcoef(x[:, c], y[:, c])[0, 1] for c in range(3) if x[:, c].std() > 1e-3)
            assert r > 0.4, (g["obj_id"], r)
            checked += 1
        assert not (valid & (regions == 0)).any()
    assert checked >= 4


def test_the_albedo_guess_knows_the_texture_under_the_hole(tiny_dataset_320):
    """An image that is exactly gain x albedo + offset per channel (linear RGB) around holes on the teabox:
    the guess fitted on the ring gives the hidden pixels back within a few levels, where Telea, knowing only
    the neighbourhood, is off by far more on the printed texture."""
    from datagen.inpaint.albedo import albedo_guess, AlbedoModels, albedo_map, linear_to_srgb, srgb_to_linear
    from datagen.markers.masks import dilate
    models = AlbedoModels(tiny_dataset_320 / "models")
    worst_guess, telea = 0.0, []
    for img, inst, K, regions in _albedo_images(tiny_dataset_320):
        j = next((j for j, g in enumerate(inst) if g["obj_id"] == 1 and (regions == j + 1).sum() > 400), None)
        if j is None:
            continue
        own = regions == j + 1
        ys, xs = np.nonzero(cv2.erode(own.astype(np.uint8), np.ones((15, 15), np.uint8)))
        if not len(ys):
            continue
        m0 = np.zeros_like(own)
        for i in np.linspace(0, len(ys) - 1, 3).astype(int):
            cv2.circle(m0.view(np.uint8), (int(xs[i]), int(ys[i])), 3, 1, -1)
        alb, valid = albedo_map(models, inst, K, regions, m0)
        gain, off = np.array([0.6, 0.8, 0.5], np.float32), np.array([0.05, 0.02, 0.08], np.float32)
        synth = img.copy()
        synth[valid] = np.rint(linear_to_srgb(gain * srgb_to_linear(alb[valid]) + off)).astype(np.uint8)
        hole = dilate(m0, 1, "square")
        marked = synth.copy()
        marked[hole] = 255
        guess, known = albedo_guess(marked, hole, alb, valid, regions)
        u = known & hole
        assert u.sum() >= 0.9 * (hole & own).sum()
        worst_guess = max(worst_guess, float(np.abs(guess[u] - synth[u]).mean()))
        tl = cv2.inpaint(marked, hole.astype(np.uint8), 3, cv2.INPAINT_TELEA)
        telea.append(float(np.abs(tl[u].astype(float) - synth[u]).mean()))
    assert telea, "no view shows the teabox large enough"
    assert worst_guess < 2.0 and worst_guess < 0.5 * np.mean(telea), (worst_guess, telea)


@pytest.mark.parametrize("version", [1, 2])
def test_older_models_still_load_and_run(tmp_path, version):
    """Models made before the object regions (version 1: 9 input channels) and before the albedo prior
    (version 2: 10) keep working, without them."""
    from datagen.inpaint.backends import MarkerMasks
    from datagen.inpaint.learned import CHANNELS, DEFAULT_CONFIG, INPUTS_V1, INPUTS_V2, LearnedRemover, RemoverNet, save_remover
    from datagen.markers.masks import dilate
    inputs = INPUTS_V1 if version == 1 else INPUTS_V2
    path = tmp_path / f"v{version}.pt"
    save_remover(path, RemoverNet(in_ch=CHANNELS[tuple(inputs)]), dict(DEFAULT_CONFIG, version=version, inputs=inputs), {})
    rem = LearnedRemover(path, device="cpu")
    img = np.full((64, 80, 3), 90, np.uint8)
    m0 = np.zeros((64, 80), bool)
    m0[30:34, 40:44] = True
    img[m0] = 250
    out = rem.remove(img, MarkerMasks(m0, dilate(m0, 4), dilate(m0, 8), np.ones((64, 80), np.uint16)))
    assert np.abs(out[m0].astype(int) - 90).max() <= 2 and np.array_equal(out[~dilate(m0, 30)], img[~dilate(m0, 30)])
