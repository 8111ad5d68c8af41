"""Training variants I-V, label noise and the BOP validator, on real tiny renders."""
from __future__ import annotations

import hashlib
import json
import shutil

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.bop.validate import validate
from datagen.perturb import sample_noise

from conftest import TINY, datagen
from helpers import far_from, read_mask, scenes


def _digest(root):
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


# ----------------------------------------------------------------------------- noise statistics (no renders)

@pytest.mark.parametrize("sigma_r, sigma_t", [(2.5, 2.0), (5.0, 8.0)])
def test_axis_noise_statistics_on_10000_instances(sigma_r, sigma_t):
    R, dt, rv = sample_noise(np.random.default_rng(1), 20000, sigma_r, sigma_t, "axis")
    assert np.all(np.abs(dt.std(0) / sigma_t - 1) < 0.03)
    assert np.all(np.abs(dt.mean(0)) < 3 * sigma_t / np.sqrt(20000))
    angle = np.degrees(Rotation.from_matrix(R).magnitude())
    assert np.mean(angle) == pytest.approx(2 * sigma_r * np.sqrt(2 / np.pi), rel=0.02)
    # the Maxwell distribution's second moment too: E[|w|^2] = 3 sigma^2
    assert np.mean(angle**2) == pytest.approx(3 * sigma_r**2, rel=0.03)


def test_euler_and_annotation_noise_models():
    R, _, _ = sample_noise(np.random.default_rng(2), 20000, 5.0, 0.0, "euler")
    e = Rotation.from_matrix(R).as_euler("xyz", degrees=True)
    assert np.all(np.abs(e.std(0) / 5.0 - 1) < 0.03)
    R, dt, _ = sample_noise(np.random.default_rng(3), 20000, 0.0, 0.0, "annotation")
    assert np.all(np.abs(dt.mean(0) - 0.1) < 0.05) and np.all(np.abs(dt.std(0) / 2.2 - 1) < 0.03)
    assert np.mean(np.degrees(Rotation.from_matrix(R).magnitude())) == pytest.approx(1.5 * 2 * np.sqrt(2 / np.pi),
                                                                                     rel=0.03)


def test_zero_sigma_is_exactly_no_noise():
    R, dt, _ = sample_noise(np.random.default_rng(0), 10, 0.0, 0.0, "axis")
    assert np.array_equal(R, np.broadcast_to(np.eye(3), R.shape)) and not dt.any()


# ----------------------------------------------------------------------------- datasets (real renders)



@pytest.fixture(scope="module")
def render_with_test(tiny_dataset_320, tmp_path_factory):
    src = tmp_path_factory.mktemp("variants_src") / "render"
    shutil.copytree(tiny_dataset_320, src)
    datagen("render", TINY, "--out", src, "--split", "test", "--seed", "1234", "--scenes", "1", "--resolution",
            "320x240", "--no-progress")
    return src


@pytest.fixture(scope="module")
def variants(render_with_test, tmp_path_factory):
    out = tmp_path_factory.mktemp("variants") / "v"
    datagen("variants", render_with_test, "--out", out, "--mix", "0.5", "--no-progress")
    return out


@pytest.mark.slow
def test_every_written_dataset_validates(tiny_dataset, render_with_test, variants):
    for ds in [tiny_dataset, render_with_test] + [variants / v for v in ("I", "II", "III", "IV", "V")]:
        rep = validate(ds)
        assert rep.ok, rep.problems[:10]
    p = datagen("validate", variants / "III")
    assert "OK" in p.stdout


@pytest.mark.slow
def test_variants_content(render_with_test, variants):
    from datagen.inpaint.learned import DEFAULT_MODEL, load_remover
    src = render_with_test / "train_pbr"
    reach = load_remover(DEFAULT_MODEL, "cpu")[1]["reach"]
    for sd in scenes(variants / "I"):
        s = sd.name
        # I and II carry identical labels (the same files, linked)
        for f in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"):
            a, b = variants / "I/train_pbr" / s / f, variants / "II/train_pbr" / s / f
            assert a.read_bytes() == b.read_bytes()
            assert a.stat().st_ino == (src / s / f).stat().st_ino, "hardlinked, not copied"
        for p in sorted((variants / "II/train_pbr" / s / "rgb").iterdir()):
            assert p.stat().st_ino == (src / s / "rgb_marker" / p.name).stat().st_ino
            ii = cv2.imread(str(p))
            iii = cv2.imread(str(variants / "III/train_pbr" / s / "rgb" / p.name))
            m8 = read_mask(src / s / "mask_marker_d8" / p.name)
            far = far_from(m8, reach)  # III's default remover may fix shadows up to its reach beyond M8
            assert np.array_equal(ii[far], iii[far]) and not np.array_equal(ii[m8], iii[m8])
        assert (variants / "I/test" / "000000" / "rgb").is_dir() and (variants / "I/test_marker/000000/rgb").is_dir()
    man = json.loads((variants / "V" / "manifest.json").read_text())
    n = man["counts"]["scenes"]
    assert len(man["mix"]["scenes_from_II"]) == round(0.5 * n)
    for s in man["mix"]["scenes_from_II"]:
        p = variants / "V/train_pbr" / f"{s:06d}" / "rgb" / "000000.png"
        assert p.stat().st_ino == (src / f"{s:06d}" / "rgb_marker" / "000000.png").stat().st_ino
    for s in man["mix"]["scenes_from_IV"]:
        p = variants / "V/train_pbr" / f"{s:06d}" / "rgb" / "000000.png"
        assert p.stat().st_ino == (src / f"{s:06d}" / "rgb_markeraug" / "000000.png").stat().st_ino
    m3 = json.loads((variants / "III" / "manifest.json").read_text())
    assert m3["inpaint"]["backend"] and m3["inpaint"]["dilations"] == [4, 8] and m3["recipe_hash"]
    targets = json.loads((variants / "I" / "test_targets_bop19.json").read_text())
    assert targets and all(t["scene_id"] == 0 for t in targets)


@pytest.mark.slow
def test_perturb_changes_labels_only_and_is_reproducible(variants, tmp_path):
    src = variants / "I"
    before = _digest(src)
    datagen("perturb", src, "--out", tmp_path / "a", "--sigma-r", "2.5", "--sigma-t", "4", "--seed", "3")
    datagen("perturb", src, "--out", tmp_path / "b", "--sigma-r", "2.5", "--sigma-t", "4", "--seed", "3")
    datagen("perturb", src, "--out", tmp_path / "zero", "--sigma-r", "0", "--sigma-t", "0")
    assert _digest(src) == before, "the input is never modified"
    for sd in scenes(src):
        a = tmp_path / "a/train_pbr" / sd.name
        assert (a / "scene_gt.json").read_bytes() == (tmp_path / "b/train_pbr" / sd.name / "scene_gt.json").read_bytes()
        assert (a / "scene_gt.json").read_bytes() != (sd / "scene_gt.json").read_bytes()
        assert (tmp_path / "zero/train_pbr" / sd.name / "scene_gt.json").read_bytes() == \
            (sd / "scene_gt.json").read_bytes()
        assert (a / "rgb" / "000000.png").stat().st_ino == (sd / "rgb" / "000000.png").stat().st_ino
        noise = json.loads((a / "scene_gt_noise.json").read_text())
        gt0, gt1 = json.loads((sd / "scene_gt.json").read_text()), json.loads((a / "scene_gt.json").read_text())
        for k in gt0:
            for i0, i1, nz in zip(gt0[k], gt1[k], noise[k]):
                assert np.allclose(np.array(i1["cam_t_m2c"]) - i0["cam_t_m2c"], nz["dt_mm"])
    assert validate(tmp_path / "a").ok
    datagen("perturb", src, "--out", tmp_path / "grid", "--grid")
    names = sorted(p.name for p in (tmp_path / "grid").iterdir())
    assert len(names) == 12 and "noiseR2.5t8" in names and all("_" not in n and "-" not in n for n in names)


def _fails(p, *needles):
    assert p.returncode != 0 and "Traceback" not in p.stderr, p.stderr
    for n in needles:
        assert n in p.stderr, (n, p.stderr)


@pytest.mark.slow
def test_bad_input_for_variants_and_perturb(render_with_test, variants, tmp_path):
    # a render folder without marker images
    bare = tmp_path / "bare"
    shutil.copytree(render_with_test, bare, ignore=shutil.ignore_patterns("rgb_marker*"))
    _fails(datagen("variants", bare, "--out", tmp_path / "o1", check=False), "rgb_marker", "missing")
    assert not (tmp_path / "o1").exists() or not any((tmp_path / "o1").iterdir())
    # a negative sigma
    _fails(datagen("perturb", variants / "I", "--out", tmp_path / "o2", "--sigma-r", "-1", "--sigma-t", "2",
                   check=False), "--sigma-r", ">= 0")
    assert not (tmp_path / "o2").exists()
    # an output folder inside the input
    _fails(datagen("perturb", variants / "I", "--out", variants / "I" / "noisy", "--sigma-r", "1", "--sigma-t", "1",
                   check=False), "inside the input")
    _fails(datagen("variants", render_with_test, "--out", render_with_test / "v", check=False), "inside")
    assert not (variants / "I" / "noisy").exists() and not (render_with_test / "v").exists()


# ----------------------------------------------------------------------------- validator catches each fault

@pytest.fixture
def broken(tiny_dataset, tmp_path):
    dst = tmp_path / "ds"
    shutil.copytree(tiny_dataset, dst)
    return dst


def _edit_json(path, fn):
    d = json.loads(path.read_text())
    fn(d)
    path.write_text(json.dumps(d))


def _problems(ds):
    rep = validate(ds)
    assert not rep.ok
    return "\n".join(rep.problems)


@pytest.mark.slow
def test_validate_catches_translations_in_metres(broken):
    sd = scenes(broken)[0]
    _edit_json(sd / "scene_gt.json", lambda d: [i.update(cam_t_m2c=[x / 1000 for x in i["cam_t_m2c"]])
                                                  for i in d["0"]])
    assert "look like metres" in _problems(broken)


def test_an_object_beside_the_lens_is_no_label_in_metres(tiny_dataset, tmp_path):
    """A label from LM-O's objects piled under shell cameras: an object 1.7 mm in front of the camera plane
    but 400 mm to the side (out of view, labelled as BOP labels every target) is in mm, and validates."""
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    sd = scenes(ds)[0]
    _edit_json(sd / "scene_gt.json", lambda d: d["0"][0].update(cam_t_m2c=[246.8384, 323.6116, 1.7261]))
    rep = validate(ds)
    assert not any("look like metres" in p for p in rep.problems), rep.problems
    _edit_json(sd / "scene_gt.json", lambda d: d["0"][0].update(cam_t_m2c=[0.2468, 0.3236, 0.0017]))
    assert any("look like metres" in p for p in validate(ds).problems)


@pytest.mark.slow
def test_validate_catches_a_wrong_depth_scale(broken):
    for sd in scenes(broken):
        _edit_json(sd / "scene_camera.json", lambda d: [c.update(depth_scale=1.0) for c in d.values()])
    assert "wrong depth_scale" in _problems(broken)


@pytest.mark.slow
def test_validate_catches_a_misnamed_mask(broken):
    sd = scenes(broken)[0]
    (sd / "mask_visib" / "000000_000000.png").rename(sd / "mask_visib" / "000000_0.png")
    out = _problems(broken)
    assert "mask_visib/000000_000000.png: missing" in out and "000000_0.png: unexpected mask file" in out


@pytest.mark.slow
def test_validate_catches_a_missing_gt_entry(broken):
    sd = scenes(broken)[0]
    _edit_json(sd / "scene_gt.json", lambda d: d.pop("1"))
    assert "scene_gt.json: image 1: missing" in _problems(broken)


@pytest.mark.slow
def test_validate_catches_a_non_orthonormal_rotation(broken):
    sd = scenes(broken)[0]
    _edit_json(sd / "scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=[x * 1.1 for x in d["0"][0]["cam_R_m2c"]]))
    assert "is not a rotation" in _problems(broken)


@pytest.mark.slow
def test_benchmark_ground_truth_off_orthonormal_is_validated_and_scored(broken, tmp_path):
    """Real BOP ground truth is up to ~1e-2 off orthonormal (an LM-O test scene: median 2.2e-4, max
    9.6e-3). Labels that far off pass `validate` and are scored by `evaluate` (their own rotations,
    orthonormalised, as the estimates: every instance right); R = 2I and NaN are still refused."""
    for record in broken.rglob(".content.datagen.json"):  # as a benchmark ships it: no datagen records
        record.unlink()
    rng = np.random.default_rng(0)
    rows, worst = ["scene_id,im_id,obj_id,score,R,t,time"], 0.0
    for sd in scenes(broken):
        gt = json.loads((sd / "scene_gt.json").read_text())
        for im, insts in gt.items():
            for inst in insts:
                R = np.array(inst["cam_R_m2c"]).reshape(3, 3)
                rows.append(f"{int(sd.name)},{im},{inst['obj_id']},1.0,{' '.join(map(str, R.ravel()))},"
                            f"{' '.join(map(str, inst['cam_t_m2c']))},-1")
                Rn = R + rng.uniform(-4e-3, 4e-3, (3, 3))
                worst = max(worst, float(np.abs(Rn @ Rn.T - np.eye(3)).max()))
                inst["cam_R_m2c"] = Rn.ravel().tolist()
        (sd / "scene_gt.json").write_text(json.dumps(gt))
    assert 5e-3 < worst < 2e-2, worst
    assert validate(broken).ok, validate(broken).problems
    (tmp_path / "est.csv").write_text("\n".join(rows) + "\n")
    ev = datagen("evaluate", "--dataset", broken, "--split", "train_pbr", "--results", tmp_path / "est.csv",
                 "--out", tmp_path / "ev")
    res = json.loads((tmp_path / "ev.json").read_text())["overall"]
    assert res["instances"] >= 4 and res["missing"] == 0 and res["add_s"] == pytest.approx(100.0), ev.stdout
    for bad, needle in ((2 * np.eye(3), "not orthonormal"), (np.full((3, 3), np.nan), "needs cam_R_m2c (9 numbers)")):
        _edit_json(scenes(broken)[0] / "scene_gt.json", lambda d: d["0"][0].update(cam_R_m2c=bad.ravel().tolist()))
        assert needle in _problems(broken)


@pytest.mark.slow
def test_validate_catches_float32_ply_type_names(broken):
    ply = broken / "models" / "obj_000001.ply"
    data = ply.read_bytes()
    head, body = data.split(b"end_header", 1)
    ply.write_bytes(head.replace(b"property float ", b"property float32 ") + b"end_header" + body)
    p = datagen("validate", broken, check=False)
    assert p.returncode == 1 and "float32" in p.stdout


# ----------------------------------------------------------------------------- perturb: validated in and out

@pytest.mark.slow
def test_perturb_refuses_an_input_that_does_not_validate(tiny_dataset, tmp_path):
    """Issue 24: perturb copied any folder; like variants it now validates its input first and writes nothing."""
    bad = tmp_path / "bad"
    shutil.copytree(tiny_dataset, bad)
    (scenes(bad)[0] / "depth" / "000001.png").unlink()
    p = datagen("perturb", bad, "--out", tmp_path / "N", "--sigma-r", "1", "--sigma-t", "1", check=False)
    _fails(p, "does not validate", "depth: image 000001 missing")
    _fails(datagen("perturb", bad, "--out", tmp_path / "G", "--grid", check=False), "does not validate")
    assert not (tmp_path / "N").exists() and not (tmp_path / "G").exists()


@pytest.mark.slow
def test_perturbed_datasets_validate_even_with_noise_beyond_the_depth_check(tiny_dataset, tmp_path):
    """Issue 24: with sigma_t 150 mm the noisy labels lie farther from the depth images than the validator's
    tolerance (one object diameter, 169-173 mm here), and perturb's output failed `validate`. The depth is
    now checked against the label minus the noise perturb recorded; the other checks see the noisy label.
    The precondition (some |dt_z| above the tolerance) is asserted, so the test exercises that check; a
    perturbation of a perturbed dataset validates too (its record holds the noise from the source)."""
    datagen("perturb", tiny_dataset, "--out", tmp_path / "a", "--sigma-r", "5", "--sigma-t", "150", "--seed", "1")
    info = json.loads((tiny_dataset / "models" / "models_info.json").read_text())
    over = 0
    for sd in scenes(tmp_path / "a"):
        gt = json.loads((sd / "scene_gt.json").read_text())
        noise = json.loads((sd / "scene_gt_noise.json").read_text())
        over += sum(abs(n["dt_mm"][2]) > info[str(g["obj_id"])]["diameter"]
                    for k in gt for g, n in zip(gt[k], noise[k]))
    assert over >= 1
    rep = validate(tmp_path / "a")
    assert rep.ok, rep.problems
    datagen("perturb", tmp_path / "a", "--out", tmp_path / "b", "--sigma-r", "1", "--sigma-t", "150", "--seed", "2")
    rep = validate(tmp_path / "b")
    assert rep.ok, rep.problems
    sd = scenes(tmp_path / "b")[0]
    n1 = json.loads((scenes(tmp_path / "a")[0] / "scene_gt_noise.json").read_text())["0"][0]
    n2 = json.loads((sd / "scene_gt_noise.json").read_text())["0"][0]
    assert np.allclose(n2["dt_from_source_mm"], np.add(n1["dt_mm"], n2["dt_mm"]))
    # an edit of the noisy labels themselves is still caught: by the content record perturb wrote
    gt_file = scenes(tmp_path / "a")[0] / "scene_gt.json"
    gt_file.write_text(gt_file.read_text().replace("[", "[ ", 1))
    assert any("content differs" in p for p in validate(tmp_path / "a").problems)
