"""Pose metrics against hand-computed cases, and results-CSV handling."""
import time

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from datagen.errors import DatagenError
from datagen.bop.reader import label_pose
from datagen.geometry import rotation_problem
from datagen.pose.evaluate import RESULTS_ROTATION_TOL, read_results_csv, write_results_csv
from datagen.pose.metrics import add, adds, auc, recall, rotation_error_deg, symmetry_rotations, translation_error_mm
from datagen.objects import ObjectLibrary

PTS = np.random.default_rng(0).normal(0, 50, (500, 3))
R0 = Rotation.from_euler("xyz", [10, -40, 70], degrees=True).as_matrix()
T0 = np.array([10.0, -20.0, 600.0])


def test_identity_pose_has_zero_error():
    assert add(R0, T0, R0, T0, PTS) == 0 and adds(R0, T0, R0, T0, PTS) == 0
    assert rotation_error_deg(R0, R0) == pytest.approx(0, abs=1e-6) and translation_error_mm(T0, T0) == 0


def test_pure_translation_gives_add_equal_to_its_length():
    d = np.array([3.0, 4.0, 12.0])  # |d| = 13
    assert add(R0, T0 + d, R0, T0, PTS) == pytest.approx(13.0)
    assert translation_error_mm(T0 + d, T0) == pytest.approx(13.0)


def test_adds_is_at_most_add():
    rng = np.random.default_rng(1)
    for _ in range(20):
        Re = Rotation.random(random_state=rng).as_matrix()
        te = T0 + rng.normal(0, 20, 3)
        assert adds(Re, te, R0, T0, PTS) <= add(Re, te, R0, T0, PTS) + 1e-9


def test_adds_is_invariant_under_the_objects_symmetries():
    block = ObjectLibrary().get("woodblock")
    pts = block.mesh.vertices  # the box's vertices: a point set with the object's symmetries
    Re = Rotation.from_euler("xyz", [5, 3, -8], degrees=True).as_matrix() @ R0
    te = T0 + [2.0, -1.0, 4.0]
    base = adds(Re, te, R0, T0, pts)
    syms = symmetry_rotations(block.info)
    assert len(syms) == 8
    for S in syms[1:]:
        assert adds(Re @ S, te, R0, T0, pts) == pytest.approx(base, abs=1e-9)
        assert add(R0 @ S, T0, R0, T0, pts) > 10  # ADD is not invariant
        assert adds(R0 @ S, T0, R0, T0, pts) == pytest.approx(0, abs=1e-9)


def test_auc_hand_computed_cases():
    assert auc([0.0, 0.0, 0.0]) == 1.0
    assert auc([np.inf, 150.0, 100.0]) == 0.0        # misses, including exactly at the 10 cm limit
    assert auc([50.0]) == pytest.approx(0.5)          # (0.1 - 0.05) / 0.1
    assert auc([0.0, np.inf]) == pytest.approx(0.5)   # pooled: every instance counts
    assert auc([20.0, 60.0]) == pytest.approx((0.08 + 0.04) / 0.2)


def test_recall_is_strictly_below_k_times_diameter():
    assert recall([9.99, 10.0, 10.01, np.inf], [100.0] * 4) == 0.25


def test_results_csv_round_trip_and_errors(tmp_path):
    p = tmp_path / "r.csv"
    write_results_csv(p, [{"scene_id": 0, "im_id": 3, "obj_id": 1, "score": 0.9, "R": R0, "t": T0, "time": 0.01}])
    rows = read_results_csv(p, {1})
    assert np.allclose(rows[0]["R"], R0, atol=1e-7) and np.allclose(rows[0]["t"], T0)
    with pytest.raises(DatagenError, match="obj_id 1 is not in"):
        read_results_csv(p, {2})
    bom = tmp_path / "bom.csv"  # as ZebraPose's merge_csv.py writes it
    bom.write_bytes(b"\xef\xbb\xbf" + p.read_bytes())
    assert np.allclose(read_results_csv(bom, {1})[0]["t"], T0)
    bad = tmp_path / "bad.csv"
    bad.write_text(p.read_text() + "0,4,1,0.5,1 0 0 0 1 0 0 0,1 2 3,-1\n")
    with pytest.raises(DatagenError, match=r"line 3: malformed row \(R needs 9 numbers"):
        read_results_csv(bad, {1})
    bad.write_text("scene,im\n")
    with pytest.raises(DatagenError, match="line 1: the header"):
        read_results_csv(bad)


def _row(R, t=T0):
    return f"0,3,1,0.9,{' '.join(f'{x:.8f}' for x in np.ravel(R))},{' '.join(map(str, t))},0.01\n"


@pytest.mark.parametrize("R, needle", [
    (1.1 * R0, "not orthonormal"),                          # a scaled rotation
    (R0 @ np.diag([1.0, 1.0, -1.0]), "a reflection"),       # det -1
    (np.arange(9.0).reshape(3, 3), "not orthonormal"),      # any matrix
    (np.zeros((3, 3)), "not orthonormal"),
])
def test_results_rows_whose_R_is_no_rotation_are_refused(tmp_path, R, needle):
    p = tmp_path / "r.csv"
    p.write_text(",".join(["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]) + "\n" + _row(R0) + _row(R))
    with pytest.raises(DatagenError) as e:
        read_results_csv(p, {1})
    msg = str(e.value)
    assert f"{p}: line 3:" in msg and "is not a rotation" in msg and needle in msg and "orthonormalise" in msg, msg


def test_results_rotations_rounded_by_other_writers_are_accepted(tmp_path):
    """4 decimals (the coarsest rounding seen in trainers' CSVs) leaves R ~1e-4 off orthonormal, inside
    the 2e-2 tolerance (the benchmarks' own labels' reach); a 1 % scale (2e-2 off) is outside it."""
    p = tmp_path / "r.csv"
    p.write_text("scene_id,im_id,obj_id,score,R,t,time\n"
                 f"0,3,1,0.9,{' '.join(f'{x:.4f}' for x in R0.ravel())},1 2 600,0.01\n")
    assert np.allclose(read_results_csv(p, {1})[0]["R"], R0, atol=1e-4)
    assert rotation_problem(1.01 * R0, RESULTS_ROTATION_TOL) is not None


def test_rotation_problem_on_hand_made_cases():
    assert rotation_problem(R0) is None and rotation_problem(np.eye(3)) is None
    assert "9" in rotation_problem(np.eye(2))
    assert "not finite" in rotation_problem(np.full((3, 3), np.nan))
    assert "a reflection" in rotation_problem(-np.eye(3))


def test_an_oversized_results_csv_is_refused_before_it_is_read(tmp_path):
    """A sparse 1 GiB file (no disk used): refused from its size at once; reading it first would take
    minutes and gigabytes. 2 s allows for a slow shared machine."""
    p = tmp_path / "huge.csv"
    with open(p, "wb") as f:
        f.truncate(1 << 30)
    t0 = time.perf_counter()
    with pytest.raises(DatagenError, match="larger than any BOP results CSV"):
        read_results_csv(p, {1})
    assert time.perf_counter() - t0 < 2


@pytest.mark.parametrize("label, needle", [
    ({"cam_R_m2c": (2 * R0).ravel().tolist(), "cam_t_m2c": [0, 0, 500]}, "cam_R_m2c is not a rotation"),
    ({"cam_R_m2c": R0.ravel().tolist(), "cam_t_m2c": [0, float("nan"), 500]}, "cam_t_m2c must be 3 finite"),
    ({"cam_R_m2c": R0.ravel().tolist()[:6], "cam_t_m2c": [0, 0, 500]}, "instead of 9"),
    ({"cam_t_m2c": [0, 0, 500]}, "needs cam_R_m2c"),
    ({"cam_R_m2c": "eye", "cam_t_m2c": [0, 0, 500]}, "lists of numbers"),
])
def test_label_poses_are_checked_with_the_place_named(label, needle):
    with pytest.raises(DatagenError) as e:
        label_pose(label, "x/scene_gt.json: image 4 instance 1")
    assert str(e.value).startswith("x/scene_gt.json: image 4 instance 1: ") and needle in str(e.value), str(e.value)
    assert "datagen validate" in str(e.value)


def test_camera_poses_are_checked_like_labels():
    cam = {"cam_R_w2c": (R0 @ np.diag([1.0, -1.0, 1.0])).ravel().tolist(), "cam_t_w2c": [0, 0, 0]}
    with pytest.raises(DatagenError, match="cam_R_w2c is not a rotation, a reflection.*fix the camera pose"):
        label_pose(cam, "x/scene_camera.json: image 3", "cam_R_w2c", "cam_t_w2c")
