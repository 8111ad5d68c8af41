"""End-to-end render tests on real tiny Blender renders (no mocks)."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from datagen.fileio import read_image
from datagen.geometry import invert_pose, make_pose, project
from datagen.objects import ObjectLibrary
from datagen.procedural import primitive_mesh

from helpers import labels, rasterize, read_mask, scenes

pytestmark = pytest.mark.slow
LIB = ObjectLibrary()


def _views(ds):
    for sd in scenes(ds):
        gt = json.loads((sd / "scene_gt.json").read_text())
        cam = json.loads((sd / "scene_camera.json").read_text())
        for im in gt:
            yield sd, int(im), gt[im], cam[im]


def test_layout(tiny_dataset):
    ds = tiny_dataset
    assert (ds / "camera.json").is_file() and (ds / "recipe.yaml").is_file()
    assert (ds / "models" / "models_info.json").is_file()
    cam = json.loads((ds / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (160, 120)
    for sd in scenes(ds):
        for d in ("rgb", "rgb_marker", "rgb_markeraug", "depth", "depth_marker", "depth_markeraug", "mask",
                  "mask_visib", "mask_marker", "mask_markeraug"):
            assert (sd / d).is_dir(), d
        gt = json.loads((sd / "scene_gt.json").read_text())
        for im, insts in gt.items():
            i = int(im)
            for d in ("rgb", "rgb_marker", "rgb_markeraug"):
                img = read_image(sd / d / f"{i:06d}.png")
                assert img.shape == (120, 160, 3) and img.dtype == np.uint8
            depth = cv2.imread(str(sd / "depth" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert depth.dtype == np.uint16 and depth.shape == (120, 160)
            for g in range(len(insts)):
                assert (sd / "mask" / f"{i:06d}_{g:06d}.png").is_file()
                assert (sd / "mask_visib" / f"{i:06d}_{g:06d}.png").is_file()
    assert (ds / "contact_sheet_train_pbr.png").is_file()


def test_projected_models_match_rendered_masks(any_camera_dataset):
    ious = []
    for sd, im, gts, cam in _views(any_camera_dataset):
        K = np.array(cam["cam_K"]).reshape(3, 3)
        for g, gt in enumerate(gts):
            mask = read_mask(sd / "mask" / f"{im:06d}_{g:06d}.png")
            if mask.sum() < 500:
                continue
            model = LIB.get(gt["obj_id"])
            proj = rasterize(K, np.array(gt["cam_R_m2c"]).reshape(3, 3), gt["cam_t_m2c"], model.mesh.vertices,
                             model.mesh.faces, mask.shape)
            ious.append((mask & proj).sum() / (mask | proj).sum())
    assert len(ious) >= 2, "too few instances of >= 500 px to test"
    assert min(ious) >= 0.98, ious


def test_mask_visib_inside_mask_and_info_consistent(any_camera_dataset):
    for sd in scenes(any_camera_dataset):
        info = json.loads((sd / "scene_gt_info.json").read_text())
        for im, insts in info.items():
            for g, inf in enumerate(insts):
                m = read_mask(sd / "mask" / f"{int(im):06d}_{g:06d}.png")
                v = read_mask(sd / "mask_visib" / f"{int(im):06d}_{g:06d}.png")
                assert not (v & ~m).any()
                assert inf["px_count_all"] >= m.sum() and inf["px_count_visib"] == v.sum()  # + beyond the image
                if m.sum():
                    assert inf["visib_fract"] == pytest.approx(v.sum() / inf["px_count_all"])


def test_gt_info_is_what_the_bop_toolkit_computes(any_camera_dataset):
    """The computation of the toolkit's scripts/calc_gt_info.py: the whole silhouette on a canvas three
    times the image (centred), boxes by misc.calc_2d_bbox ([x_min, y_min, x_max - x_min, y_max - y_min],
    [-1] * 4 when no pixel is visible), px_count_valid over the in-image silhouette. Inside the image
    the silhouette is the rendered mask; beyond it, this test casts the pixel-centre rays itself with
    trimesh's own (non-Embree) intersector."""
    from trimesh.ray.ray_triangle import RayMeshIntersector

    def calc_2d_bbox(xs, ys):
        return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]

    truncated = checked = 0
    for sd, im, gts, cam in _views(any_camera_dataset):
        infos = json.loads((sd / "scene_gt_info.json").read_text())[str(im)]
        K = np.array(cam["cam_K"]).reshape(3, 3)
        depth = cv2.imread(str(sd / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
        H, W = depth.shape
        for g, gt in enumerate(gts):
            mask = read_mask(sd / "mask" / f"{im:06d}_{g:06d}.png")
            visib = read_mask(sd / "mask_visib" / f"{im:06d}_{g:06d}.png")
            R, t = np.array(gt["cam_R_m2c"]).reshape(3, 3), np.array(gt["cam_t_m2c"], float)
            tm = LIB.get(gt["obj_id"]).trimesh
            assert ((tm.vertices @ R.T + t)[:, 2] > 1).all(), "models crossing the camera plane are not covered here"
            uv = project(K, R, t, tm.vertices)
            x0, y0 = np.maximum(np.floor(uv.min(0)).astype(int) - 1, (-W, -H))
            x1, y1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 1, (2 * W - 1, 2 * H - 1))
            xs, ys = (a.ravel() for a in np.meshgrid(np.arange(x0, x1 + 1), np.arange(y0, y1 + 1)))
            out = (xs < 0) | (ys < 0) | (xs >= W) | (ys >= H)
            xs, ys = xs[out], ys[out]
            hit = np.zeros(0, bool)
            if len(xs):
                d = np.stack([xs, ys, np.ones_like(xs)], 1) @ np.linalg.inv(K).T @ R  # model frame
                hit = RayMeshIntersector(tm).intersects_any(np.broadcast_to(-R.T @ t, d.shape), d)
            my, mx = np.nonzero(mask)
            all_x, all_y = np.concatenate([mx, xs[hit]]), np.concatenate([my, ys[hit]])
            n_all, n_visib = len(all_x), int(visib.sum())
            want = {"px_count_all": n_all, "px_count_valid": int((mask & (depth > 0)).sum()),
                    "px_count_visib": n_visib, "visib_fract": n_visib / n_all if n_all else 0.0,
                    "bbox_obj": calc_2d_bbox(all_x, all_y) if n_visib else [-1, -1, -1, -1],
                    "bbox_visib": calc_2d_bbox(*np.nonzero(visib)[::-1]) if n_visib else [-1, -1, -1, -1]}
            got = infos[g]
            assert got["visib_fract"] == pytest.approx(want.pop("visib_fract"), abs=1e-12), (sd, im, g)
            assert {k: got[k] for k in want} == want, (sd, im, g)
            truncated += int(hit.any())
            checked += 1
    assert checked and truncated, "some instance reaches beyond the image, so the amodal part is tested"


def test_depth_lies_on_posed_model(any_camera_dataset):
    errors = []
    for sd, im, gts, cam in _views(any_camera_dataset):
        K = np.array(cam["cam_K"]).reshape(3, 3)
        depth = cv2.imread(str(sd / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED) * cam["depth_scale"]
        for g, gt in enumerate(gts):
            vis = read_mask(sd / "mask_visib" / f"{im:06d}_{g:06d}.png")
            # skip the silhouette's outermost pixels, where the pixel-centre ray grazes the surface
            core = cv2.erode(vis.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
            ys, xs = np.nonzero(core & (depth > 0))
            if len(xs) < 20:
                continue
            z = depth[ys, xs]
            pts_c = np.stack([(xs - K[0, 2]) * z / K[0, 0], (ys - K[1, 2]) * z / K[1, 1], z], 1)
            R, t = np.array(gt["cam_R_m2c"]).reshape(3, 3), np.array(gt["cam_t_m2c"])
            pts_m = (pts_c - t) @ R
            tm = LIB.get(gt["obj_id"]).trimesh
            _, d, _ = trimesh.proximity.closest_point(tm, pts_m)
            errors.append(float(np.median(d)))
    assert errors and max(errors) <= 1.0, errors


def test_marker_ground_truth_matches_marker_masks(any_camera_dataset):
    checked_visible = checked_hidden = 0
    for sd, im, gts, cam in _views(any_camera_dataset):
        K = np.array(cam["cam_K"]).reshape(3, 3)
        markers = json.loads((sd / "scene_markers.json").read_text())[str(im)]
        for variant in ("marker", "markeraug"):
            mask = read_mask(sd / f"mask_{variant}" / f"{im:06d}.png")
            ids = cv2.imread(str(sd / f"mask_{variant}_id" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(ids > 0, mask)
            assert mask.sum() == sum(m["px_count"] for m in markers[variant])
            for m in markers[variant]:
                assert (ids == m["marker_id"] + 1).sum() == m["px_count"]
            ys, xs = np.nonzero(mask)
            for m in markers[variant]:
                gt = gts[m["gt_id"]]
                assert gt["obj_id"] == m["obj_id"]
                R, t = np.array(gt["cam_R_m2c"]).reshape(3, 3), np.array(gt["cam_t_m2c"])
                assert np.allclose(R @ np.array(m["center_model"]) + t, m["center_cam"], atol=1e-6)
                # the sphere touches its host: centre at radius from the surface
                _, d, _ = trimesh.proximity.closest_point(LIB.get(m["obj_id"]).trimesh, [m["center_model"]])
                assert d[0] == pytest.approx(m["radius"], abs=0.05)
                u, v = project(K, np.eye(3), np.zeros(3), np.array([m["center_cam"]]))[0]
                r_px = max(K[0, 0], K[1, 1]) * m["radius"] / m["center_cam"][2]
                if m["visible"]:
                    checked_visible += 1
                    assert m["px_count"] > 0
                    dist = np.hypot(xs - u, ys - v).min()
                    assert dist <= r_px + 1.0
                    if m["px_count"] >= 0.6 * np.pi * r_px**2:  # mostly unoccluded: the centre shows
                        assert mask[int(round(v)), int(round(u))]
                else:
                    checked_hidden += 1
                    assert m["px_count"] == 0
    assert checked_visible > 0 and checked_hidden > 0


def test_twins_differ_only_near_markers(any_camera_dataset):
    diffs = []
    for sd, im, gts, cam in _views(any_camera_dataset):
        plain = read_image(sd / "rgb" / f"{im:06d}.png").astype(float)
        d_plain = cv2.imread(str(sd / "depth" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
        for variant in ("marker", "markeraug"):
            twin = read_image(sd / f"rgb_{variant}" / f"{im:06d}.png").astype(float)
            mask = read_mask(sd / f"mask_{variant}" / f"{im:06d}.png").astype(np.uint8)
            near = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (51, 51))) > 0
            diffs.append(np.abs(plain - twin)[~near].mean())
            # depth of the twins differs exactly where markers are
            d_twin = cv2.imread(str(sd / f"depth_{variant}" / f"{im:06d}.png"), cv2.IMREAD_UNCHANGED)
            assert np.array_equal(d_plain[mask == 0], d_twin[mask == 0])
    print(f"twin mean |diff| outside 25 px of markers: max {max(diffs):.3f}, mean {np.mean(diffs):.3f} (0-255)")
    # Same Cycles seed and scene: far from markers only the light they bounce or block changes.
    assert max(diffs) <= 2.0


def _world_meshes(sd):
    world = json.loads((sd / "scene_world.json").read_text())
    out = []
    for o in world["objects"]:
        if not o["in_room"]:
            continue
        md = LIB.get(o["obj_id"]).mesh if o["obj_id"] is not None else primitive_mesh(o["primitive"]["kind"],
                                                                                      o["primitive"]["dims"])
        out.append((o, trimesh.Trimesh(md.vertices, md.faces, process=False), np.array(o["pose"])))
    return world, out


def test_physics_settled_on_floor_without_interpenetration(tiny_dataset):
    for sd in scenes(tiny_dataset):
        world, objs = _world_meshes(sd)
        ph = world["physics"]
        assert ph["settled"], ph
        assert ph["final_linear_speed_mm_s"] < 2.0 and ph["final_angular_speed_deg_s"] < 2.0
        hulls = []
        for o, tm, T in objs:
            v = tm.vertices @ T[:3, :3].T + T[:3, 3]
            assert v[:, 2].min() >= -1.0, f"{o['name']} is below the floor"
            hulls.append(trimesh.Trimesh(v, process=False).convex_hull)
        # the collision shapes are convex hulls: measure how deep each hull's surface enters another
        for i, a in enumerate(hulls):
            pts = np.concatenate([a.vertices, a.sample(3000, seed=1)])
            for j, b in enumerate(hulls):
                if i == j or np.linalg.norm(a.centroid - b.centroid) > (a.extents.max() + b.extents.max()):
                    continue
                depth = b.nearest.signed_distance(pts).max()  # positive inside
                assert depth <= 2.0, f"{sd.name}: {objs[i][0]['name']} enters {objs[j][0]['name']} by {depth:.2f} mm"


def test_labels_in_world_agree_with_scene_world(tiny_dataset):
    """scene_gt (camera frame) and cam_R/t_w2c compose to the settled world pose."""
    for sd in scenes(tiny_dataset):
        world = json.loads((sd / "scene_world.json").read_text())
        targets = [o for o in world["objects"] if o["role"] == "target" and o["in_room"]]
        gt = json.loads((sd / "scene_gt.json").read_text())
        cam = json.loads((sd / "scene_camera.json").read_text())
        for im in gt:
            Tcw = make_pose(np.array(cam[im]["cam_R_w2c"]).reshape(3, 3), cam[im]["cam_t_w2c"])
            for g, o in zip(gt[im], targets):
                Tco = make_pose(np.array(g["cam_R_m2c"]).reshape(3, 3), g["cam_t_m2c"])
                assert np.allclose(invert_pose(Tcw) @ Tco, np.array(o["pose"]), atol=1e-6)
                R = np.array(g["cam_R_m2c"]).reshape(3, 3)
                assert np.allclose(R @ R.T, np.eye(3), atol=1e-6) and np.linalg.det(R) == pytest.approx(1.0)


def test_same_seed_same_labels(tiny_dataset, tiny_dataset_again):
    a, b = labels(tiny_dataset), labels(tiny_dataset_again)
    assert a == b
    # and, on one machine, identical images
    for sd in scenes(tiny_dataset):
        for d in ("rgb", "rgb_marker", "depth"):
            for p in sorted((sd / d).iterdir()):
                q = tiny_dataset_again / "train_pbr" / sd.name / d / p.name
                assert p.read_bytes() == q.read_bytes(), p


def test_labels_cast_at_the_scene_meshes_equal_the_cycles_label_renders(any_camera_dataset):
    """An independent path to the labels: pixel-centre rays cast by Embree at the world meshes of
    scene_world.json, the room and the marker spheres give the same masks and depth as Cycles."""
    from datagen.bench import bench_raycast_labels
    r = bench_raycast_labels(any_camera_dataset, max_views=4)
    d = r["pixels_differing"]
    assert r["views"] == 4
    assert d["mask"] + d["mask_visib"] + d["mask_marker"] + d["depth"] <= 1e-3 * r["pixels"], d
