"""The GDR estimator's geometry: coordinate targets, PnP from maps, symmetric targets; its bad inputs."""
from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from datagen.errors import DatagenError
from datagen.pose.coords import CoordCache, ObjectModel, closest_symmetric, load_models
from datagen.pose.data import ImageCache, crop_affine, crop_box, load_items
from datagen.pose.gdr import MAP, gdr_sample, map_pixels, solve_pnp
from datagen.raycast import cast_object

from conftest import datagen


def _setup(ds):
    items = load_items(ds, "train_pbr")
    models = load_models(ds, sorted({it.obj_id for it in items}))
    return items, models, CoordCache(models), ImageCache()


def test_coordinate_targets_reproject_onto_their_pixels_and_cover_the_rendered_mask(tiny_dataset):
    items, models, cache, images = _setup(tiny_dataset)
    errs, ious = [], []
    for it in items:
        img = images.get(it.image)
        tg = cache.get(it.obj_id, it.K, it.R, it.t, img.shape[:2])
        ys, xs = np.nonzero(tg.mask)
        P = models[it.obj_id].denormalise(tg.xyz[ys, xs])
        # the can's targets are its closest symmetric equivalent: project with that pose
        Rs, ts = closest_symmetric(it.K, it.R, it.t, models[it.obj_id].syms)
        uv = (P @ Rs.T + ts) @ it.K.T
        errs.append(np.linalg.norm(uv[:, :2] / uv[:, 2:] - np.stack([xs + tg.x0, ys + tg.y0], 1), axis=1))
        # the rendered full mask is the same silhouette
        import cv2
        m = cv2.imread(str(it.image.parent.parent / "mask" / f"{it.im_id:06d}_{it.inst:06d}.png"), 0) > 0
        cast = np.zeros_like(m)
        inside = (ys + tg.y0 >= 0) & (ys + tg.y0 < m.shape[0]) & (xs + tg.x0 >= 0) & (xs + tg.x0 < m.shape[1])
        cast[(ys + tg.y0)[inside], (xs + tg.x0)[inside]] = True
        ious.append((m & cast).sum() / max(1, (m | cast).sum()))
    errs = np.concatenate(errs)
    assert np.median(errs) < 0.1 and errs.max() < 0.5, (np.median(errs), errs.max())
    assert min(ious) > 0.9, ious


def test_pnp_recovers_a_known_pose_exactly_from_exact_maps(tiny_dataset):
    items, models, cache, images = _setup(tiny_dataset)
    for it in items:
        m = models[it.obj_id]
        c, s = crop_box(it.box)
        # exact maps: cast the map's own pixel centres (the crop affine composed with K is a camera)
        A = np.vstack([crop_affine(c, s, MAP), [0, 0, 1]])
        hits = cast_object(m.mesh, A @ it.K, it.R, it.t, (MAP, MAP))
        xyz = np.zeros((3, MAP, MAP))
        xyz[:, hits.ys, hits.xs] = m.normalise(hits.points).T
        mask = np.zeros((MAP, MAP), bool)
        mask[hits.ys, hits.xs] = True
        R, t = solve_pnp(xyz, mask, map_pixels(c, s), it.K, m)
        assert np.abs(R - it.R).max() < 1e-5 and np.linalg.norm(t - it.t) < 1e-3, (R - it.R, t - it.t)
        # the training targets (cached full-resolution cast, warped into the map) are close to exact
        _, (txyz, vis, _, _), c2, s2, th = gdr_sample(it, images, cache, m, 100.0, None)
        R2, t2 = solve_pnp(txyz, txyz.sum(0) > 0, map_pixels(c2, s2, th), it.K, m)
        angle2 = np.degrees(np.arccos(np.clip((np.trace(R2.T @ closest_symmetric(it.K, it.R, it.t, m.syms)[0]) - 1)
                                              / 2, -1, 1)))
        assert angle2 < 2.0 and np.linalg.norm(t2 - it.t) < 5.0, (angle2, t2 - it.t)


def test_symmetric_target_is_the_closest_symmetric_equivalent(tiny_dataset):
    items, models, cache, images = _setup(tiny_dataset)
    can = models[2]
    assert len(can.syms) > 1
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation
    from datagen.pose.geometry import view_rotation
    K = items[0].K
    for _ in range(20):
        R = Rotation.random(random_state=rng).as_matrix()
        t = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(400, 700)])
        Rs, ts = closest_symmetric(K, R, t, can.syms)
        o = K @ t
        Rv = view_rotation(np.linalg.inv(K) @ np.array([o[0] / o[2], o[1] / o[2], 1]))
        angles = [np.arccos(np.clip((np.trace(Rv.T @ R @ S[:3, :3]) - 1) / 2, -1, 1)) for S in can.syms]
        got = np.arccos(np.clip((np.trace(Rv.T @ Rs) - 1) / 2, -1, 1))
        assert got <= min(angles) + 1e-9
        # an equivalent pose: the same silhouette
        a = cast_object(can.mesh, K, R, t, (60, 80))
        b = cast_object(can.mesh, K, Rs, ts, (60, 80))
        sa, sb = set(zip(a.ys, a.xs)), set(zip(b.ys, b.xs))
        assert len(sa ^ sb) <= 0.02 * len(sa | sb) + 2
    # an asymmetric object keeps its label
    box = models[1]
    R = Rotation.random(random_state=rng).as_matrix()
    t = np.array([0.0, 0.0, 500.0])
    Rs, ts = closest_symmetric(K, R, t, box.syms)
    assert np.array_equal(Rs, R) and np.array_equal(ts, t)


def test_bad_inputs_name_the_file(tiny_dataset, tmp_path):
    # a dataset without models
    bare = tmp_path / "bare"
    shutil.copytree(tiny_dataset, bare, ignore=shutil.ignore_patterns("models*"))
    p = datagen("train", bare, "--out", tmp_path / "r1", "--epochs", "1", "--no-progress", check=False)
    assert p.returncode == 2 and "models_info.json not found" in p.stderr and str(bare) in p.stderr
    # a degenerate mesh: no coordinate targets are possible
    flat = tmp_path / "flat"
    shutil.copytree(tiny_dataset, flat)
    info = json.loads((flat / "models" / "models_info.json").read_text())
    with pytest.raises(DatagenError, match="degenerate mesh"):
        ObjectModel(flat, 1, info["1"] | {"size_z": 0.0})
    ply = flat / "models" / "obj_000001.ply"
    ply.write_text("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
                   "element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n2 0 0\n3 0 1 2\n")
    p = datagen("train", flat, "--out", tmp_path / "r2", "--epochs", "1", "--no-progress", check=False)
    # validation names the model box that no longer matches the mesh, before any training
    assert p.returncode == 2 and "models_info.json: obj 1" in p.stderr and "Traceback" not in p.stderr, p.stderr
    assert not (tmp_path / "r2" / "model.pt").exists()
    # a NaN label
    nan = tmp_path / "nan"
    shutil.copytree(tiny_dataset, nan)
    gt_file = sorted((nan / "train_pbr").iterdir())[0] / "scene_gt.json"
    gt = json.loads(gt_file.read_text())
    first = next(iter(gt))
    gt[first][0]["cam_t_m2c"][2] = float("nan")
    gt_file.write_text(json.dumps(gt))
    p = datagen("train", nan, "--out", tmp_path / "r3", "--epochs", "1", "--no-progress", check=False)
    assert p.returncode == 2 and "scene_gt.json" in p.stderr and "Traceback" not in p.stderr, p.stderr
    # training never writes into the dataset folder
    p = datagen("train", tiny_dataset, "--out", tiny_dataset / "run", "--epochs", "1", "--no-progress", check=False)
    assert p.returncode == 2 and not (tiny_dataset / "run").exists()


def test_results_of_another_dataset_are_refused(tiny_dataset, tmp_path):
    gt = json.loads((tiny_dataset / "train_pbr" / "000000" / "scene_gt.json").read_text())
    g = gt["0"][0]
    csv = tmp_path / "other.csv"
    csv.write_text("scene_id,im_id,obj_id,score,R,t,time\n"
                   f"0,0,{g['obj_id']},1,{' '.join(map(str, g['cam_R_m2c']))},{' '.join(map(str, g['cam_t_m2c']))},1\n"
                   f"77,3,{g['obj_id']},1,{' '.join(map(str, g['cam_R_m2c']))},{' '.join(map(str, g['cam_t_m2c']))},1\n")
    p = datagen("evaluate", "--dataset", tiny_dataset, "--split", "train_pbr", "--results", csv, check=False)
    assert p.returncode == 2 and "other.csv: row 2 (scene_id 77, im_id 3)" in p.stderr and "another dataset" in p.stderr


def test_weight_average_is_a_running_mean_then_an_ema_of_weights_and_batchnorm_statistics():
    """model.pt's weights (`--ema`): the first updates are the plain mean of the weights seen, so the
    random initialisation carries no weight; after 1 / (1 - decay) updates each step decays by `decay`;
    batch-norm statistics are averaged too and its step count is the model's own."""
    import torch
    from datagen.pose.gdr import GDRNet
    from datagen.pose.train import WeightAverage, ema_decay
    torch.manual_seed(0)
    net = GDRNet(1)
    avg = WeightAverage(net, 0.75)
    seen = []
    for _ in range(12):
        with torch.no_grad():
            for p in list(net.parameters()) + [b for b in net.buffers() if b.is_floating_point()]:
                p.add_(torch.randn_like(p))
            for b in net.buffers():
                if not b.is_floating_point():
                    b.add_(1)
        seen.append({k: v.clone() for k, v in net.state_dict().items()})
        avg.update(net)
    got = avg.weights()
    for name in ("e1.0.0.weight", "e1.0.1.running_mean"):
        ref = seen[0][name]
        for n in range(1, 12):
            d = min(0.75, n / (n + 1))
            ref = d * ref + (1 - d) * seen[n][name]
        assert torch.allclose(got[name], ref, atol=1e-5), name
        assert not torch.allclose(got[name], seen[-1][name], atol=1e-3)  # an average, not the last weights
    assert torch.allclose(WeightAverage(net, 0.5).weights()["e1.0.0.weight"], net.state_dict()["e1.0.0.weight"])
    assert int(got["e1.0.1.num_batches_tracked"]) == int(seen[-1]["e1.0.1.num_batches_tracked"])
    # the span is a fraction of the run: 10 % of 2880 steps is a decay of 1 - 1/288; under 2 steps, none
    assert ema_decay(0.1, 2880) == pytest.approx(1 - 1 / 288) and ema_decay(0.1, 19) == 0.0 and ema_decay(0.0, 10**6) == 0.0
