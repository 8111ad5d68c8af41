"""Errors by stage (datagen.pose.stages): the pose split into rotation up to symmetry, translation across
the image and in depth; the visible masks ray-cast from the annotated objects, checked against the
renderer's own mask_visib."""
from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation


def test_pose_errors_split_rotation_up_to_symmetry_and_translation_by_axis(tiny_dataset_320, tmp_path):
    """Estimates made from the labels: each turned 40 degrees about the model's z axis (the can's axis of
    symmetry) and moved by (3, 4, -12) mm in the camera. The can's rotation error up to symmetry is ~0 and
    the teabox's the whole 40; across the image 5 mm, in depth -12 (too near)."""
    from datagen.pose.evaluate import GroundTruth, evaluate_files, write_results_csv
    gt = GroundTruth(tiny_dataset_320, "train_pbr")
    turn = Rotation.from_euler("z", 40, degrees=True).as_matrix()
    rows = [{"scene_id": s, "im_id": i, "obj_id": o, "score": 1.0, "R": R @ turn, "t": t + np.array([3.0, 4.0, -12.0])}
            for s, i, o, R, t in gt.instances]
    write_results_csv(tmp_path / "est.csv", rows)
    res = evaluate_files(tiny_dataset_320, "train_pbr", tmp_path / "est.csv", gt=gt)
    objs = {r["obj_id"] for r in res["instances"]}
    assert objs == {1, 2}, objs
    for r in res["instances"]:
        assert r["re"] == pytest.approx(40, abs=1e-3)
        assert r["re_sym"] == (pytest.approx(0, abs=0.6) if r["obj_id"] == 2 else pytest.approx(40, abs=1e-3)), r
        assert r["txy"] == pytest.approx(5.0, abs=1e-4) and r["tz"] == pytest.approx(-12.0, abs=1e-4), r


def test_rotation_error_up_to_symmetry_takes_products_of_continuous_and_discrete():
    """A cylinder that also flips end over end (continuous about z, discrete 180 degrees about x): a turn about
    z after the flip is the same object, so its error is 0; a 30 degree tilt is 30 whatever the symmetries."""
    from datagen.pose.metrics import symmetric_rotation_error_deg, symmetry_rotations
    flip = np.diag([1.0, -1.0, -1.0, 1.0]).ravel().tolist()
    syms = symmetry_rotations({"symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}],
                               "symmetries_discrete": [flip]}, n_continuous=360)
    Rg = Rotation.from_euler("xyz", [10, 50, -20], degrees=True).as_matrix()
    same = Rg @ Rotation.from_euler("z", 77, degrees=True).as_matrix() @ np.diag([1.0, -1.0, -1.0])
    assert symmetric_rotation_error_deg(same, Rg, syms) == pytest.approx(0, abs=0.6)
    tilt = Rg @ Rotation.from_euler("x", 30, degrees=True).as_matrix()
    assert symmetric_rotation_error_deg(tilt, Rg, syms) == pytest.approx(30, abs=0.6)


def _pixels(patch, x0, y0, shape):
    H, W = shape
    ys, xs = np.nonzero(patch)
    ys, xs = ys + y0, xs + x0
    ok = (ys >= 0) & (ys < H) & (xs >= 0) & (xs < W)
    out = np.zeros(shape, bool)
    out[ys[ok], xs[ok]] = True
    return out


def test_ray_cast_visible_masks_match_the_rendered_ones(tiny_dataset_320):
    """A split without mask_visib gets its visible masks ray-cast from the annotated objects, the nearest
    surface winning. On a render they must agree with Blender's mask_visib: every rendered visible pixel is
    in the cast one (only unannotated distractors can hide more), and the cast masks fit the rendered ones
    at least as well as the bare silhouettes do."""
    from datagen.bop.dataset import open_dataset
    from datagen.pose.coords import CoordCache, load_models
    from datagen.pose.data import ImageCache, load_items
    from datagen.pose.stages import _visible
    ds = open_dataset(tiny_dataset_320)
    items = load_items(ds, "train_pbr", min_visib=0.0)
    models = load_models(ds, sorted({it.obj_id for it in items}))
    cache, images = CoordCache(models, None), ImageCache()
    vis = _visible(ds, "train_pbr", items, cache, images)
    cover, iou, iou_full = [], [], []
    for it in items:
        shape = images.get(it.image).shape[:2]
        tg = cache.get(it.obj_id, it.K, it.R, it.t, shape)
        mine = _pixels(vis[it.scene_id, it.im_id, it.inst], tg.x0, tg.y0, shape)
        full = _pixels(tg.mask, tg.x0, tg.y0, shape)
        theirs = images.mask(it) > 0
        if not theirs.any():
            continue
        cover.append((mine & theirs).sum() / theirs.sum())
        iou.append((mine & theirs).sum() / (mine | theirs).sum())
        iou_full.append((full & theirs).sum() / (full | theirs).sum())
    assert len(cover) >= 6, len(cover)
    assert np.mean(cover) >= 0.98 and min(cover) >= 0.9, cover
    assert np.mean(iou) >= 0.85 and all(a >= b - 1e-9 for a, b in zip(iou, iou_full)), (iou, iou_full)


@pytest.mark.slow
def test_real_test_reports_errors_by_stage_on_photos_beside_renders(tiny_dataset_320, tmp_path):
    """`datagen real-test --renders`: a run's errors by stage on a split of photos (the training views upscaled
    2x as JPEG, from another camera, without masks) beside the same figures on the renders themselves. The
    images are the same, so the figures must be close: the photos' masks are ray-cast and the renders' read
    from mask_visib, their crops come through another K. The floor has pose figures and no maps."""
    from conftest import datagen
    from datagen.pose.realcompare import result_name
    from datagen.pose.train import train
    from test_realtest import _photo_split
    real, _ = _photo_split(tiny_dataset_320, tmp_path / "photos", {1: 7, 2: 3})
    train(tiny_dataset_320, tmp_path / "run", epochs=3, seed=0, device="cpu", progress=False)
    out = tmp_path / "rt"
    p = datagen("real-test", "--real", f"{real}:test", "--run", f"a={tmp_path / 'run'}", "--out", out, "--device", "cpu",
                "--renders", f"{tiny_dataset_320}:train_pbr")
    s = json.loads((out / "real_test.json").read_text())
    assert "Errors by stage" in p.stdout and "| a | all |" in p.stdout
    photo, render = s["stages"]["a"]["real"][0]["overall"], s["stages"]["a"]["renders"][0]["overall"]
    for f in ("rot_deg", "txy_mm", "tz_mm", "mask_iou", "coord_mm"):
        assert photo[f] is not None and render[f] is not None, (f, photo, render)
    assert abs(photo["mask_iou"] - render["mask_iou"]) <= 0.1, (photo, render)
    assert photo["coord_mm"] == pytest.approx(render["coord_mm"], rel=0.25), (photo, render)
    assert photo["rot_deg"] == pytest.approx(render["rot_deg"], rel=0.25, abs=3), (photo, render)
    floor = s["stages"]["mean pose"]["real"][0]["overall"]
    assert floor["rot_deg"] is not None and floor["mask_iou"] is None and s["stages"]["mean pose"]["renders"] is None
    # a rerun reuses every CSV and the figures by stage, and gives the same report
    csvs = {q.name: q.stat().st_mtime_ns for q in (out / "results").iterdir()}
    assert set(csvs) == {"a-0.csv", "a-0.renders.csv", result_name("mean pose", 0)}, csvs
    datagen("real-test", "--real", f"{real}:test", "--run", f"a={tmp_path / 'run'}", "--out", out, "--device", "cpu",
            "--renders", f"{tiny_dataset_320}:train_pbr")
    assert {q.name: q.stat().st_mtime_ns for q in (out / "results").iterdir()} == csvs
    assert json.loads((out / "real_test.json").read_text())["stages"] == s["stages"]
