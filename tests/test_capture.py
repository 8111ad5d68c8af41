"""`datagen capture` on a COLMAP reconstruction the test builds from a real render.

The render (tests/conftest.py, tiny_dataset_320, scene 000000) gives exact cameras, depth, marker
centres and exact marker masks. From it the test writes what a user would bring from the field:

- a COLMAP model (pycolmap.Reconstruction, written as binary) with one OPENCV camera whose pinhole
  part is the render's K (COLMAP's pixel convention: cx + 0.5) and k1 = -0.2, k2 = 0.05,
  p1 = 0.001, p2 = -0.0005, and the render's poses in COLMAP units: the COLMAP world is the
  motion-capture frame under a known similarity (scale 0.001, i.e. metres, a rotation and an offset);
- distorted images and depth: the rendered rgb_marker/depth_marker resampled through the forward
  distortion (linear for colour, nearest for depth);
- a motion-capture markers file: the marker centres in a "mocap" frame (another rigid transform of
  the render's world), mm;
- the similarity mocap mm -> COLMAP (given), or marker pixel observations to fit it from.

Then `capture_dataset` undistorts it, `make_masks` runs on the result with the written markers file,
and M0 is compared with the render's exact marker masks. A second model (build_mixed_capture) gives
each of the render's four views its own camera (four sizes, intrinsics and distortion models), as a
COLMAP model with one camera per image has them.
"""
from __future__ import annotations

import json
import os
import shutil

import cv2
import numpy as np
import pycolmap
import pytest

from datagen.bop.validate import validate
from datagen.capture import capture_dataset
from datagen.cli import build_parser
from datagen.errors import DatagenError
from datagen.geometry import invert_pose, make_pose
from datagen.markers.stage import make_masks

from helpers import read_mask

pytestmark = pytest.mark.slow

DIST = [-0.2, 0.05, 0.001, -0.0005]          # OPENCV k1, k2, p1, p2
SCALE = 0.001                                # COLMAP units per mm (a model in metres)
BORDER = 4                                   # pixels left out of the comparison at the image border


def _rot(axis, deg):
    return cv2.Rodrigues(np.asarray(axis, float) / np.linalg.norm(axis) * np.radians(deg))[0]


# mocap frame from the render's world (mm), and COLMAP from mocap (the similarity under test)
R_MW, T_MW = _rot([1, 2, 3], 40), np.array([250.0, -120.0, 80.0])
R_CM, T_CM = _rot([-2, 1, 0.5], 75), np.array([0.4, -0.3, 1.2])


def iou(a, b):
    u = (a | b).sum()
    return (a & b).sum() / u if u else 1.0


def interior(m):
    m = m.copy()
    m[:BORDER], m[-BORDER:], m[:, :BORDER], m[:, -BORDER:] = False, False, False, False
    return m


def distortion_maps(cam, K):
    """Forward distortion: each pixel of the distorted camera `cam` looks up the render (pinhole K)
    pixel of its ray."""
    W, H = cam.width, cam.height
    gx, gy = np.meshgrid(np.arange(W), np.arange(H))
    xy = np.asarray(cam.cam_from_img(np.stack([gx.ravel() + 0.5, gy.ravel() + 0.5], 1).astype(float)))
    mx = (K[0, 0] * xy[:, 0] + K[0, 2]).reshape(H, W).astype(np.float32)
    my = (K[1, 1] * xy[:, 1] + K[1, 2]).reshape(H, W).astype(np.float32)
    return mx, my


A_CR = make_pose(SCALE * R_CM @ R_MW, SCALE * R_CM @ T_MW + T_CM)          # COLMAP from render world


def colmap_pose(cam_entry):
    """A render view's world-to-camera pose (mm) as COLMAP's cam_from_world (COLMAP units)."""
    Tcw = make_pose(np.array(cam_entry["cam_R_w2c"]).reshape(3, 3), cam_entry["cam_t_w2c"])   # mm
    # camera in COLMAP units: x_cam_colmap = SCALE * (Tcw @ x_world) with x_world = A^-1 x_colmap
    M = Tcw @ np.linalg.inv(A_CR)       # camera mm from COLMAP
    M[:3] *= SCALE                      # camera COLMAP units from COLMAP: a rigid transform
    assert np.allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3), atol=1e-9)
    return pycolmap.Rigid3d(M[:3])


def markers_mocap(cam_entry, smk_entry):
    """The view's marker centres in the mocap frame (mm)."""
    Twc = invert_pose(make_pose(np.array(cam_entry["cam_R_w2c"]).reshape(3, 3), cam_entry["cam_t_w2c"]))
    return [R_MW @ (Twc[:3, :3] @ m["center_cam"] + Twc[:3, 3]) + T_MW for m in smk_entry["marker"]]


def build_capture(ds, root, depth_kind="png"):
    """Write a COLMAP model, distorted images (+ depth), the mocap markers file and the similarity."""
    sd = ds / "train_pbr" / "000000"
    cams = json.loads((sd / "scene_camera.json").read_text())
    smk = json.loads((sd / "scene_markers.json").read_text())
    K = np.array(cams["0"]["cam_K"]).reshape(3, 3)
    H, W = cv2.imread(str(sd / "rgb_marker" / "000000.png")).shape[:2]
    cam = pycolmap.Camera.create_from_model_name(1, "OPENCV", float(K[0, 0]), W, H)
    cam.params = [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, *DIST]
    mx, my = distortion_maps(cam, K)
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    ims = sorted(cams, key=int)
    for i in ims:
        name = f"frame_{int(i):04d}.png"
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=1, image_id=int(i) + 1),
                                         colmap_pose(cams[i]))
        rgb = cv2.imread(str(sd / "rgb_marker" / f"{int(i):06d}.png"))
        cv2.imwrite(str(root / "images" / name), cv2.remap(rgb, mx, my, cv2.INTER_LINEAR,
                                                           borderMode=cv2.BORDER_REPLICATE))
        d = cv2.imread(str(sd / "depth_marker" / f"{int(i):06d}.png"), cv2.IMREAD_UNCHANGED)
        dd = cv2.remap(d, mx, my, cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        if depth_kind == "png":
            cv2.imwrite(str(root / "depth" / name), dd)     # uint16, 0.1 mm (the render's depth_scale)
        else:   # COLMAP .bin depth maps are in COLMAP units
            z = (dd.astype(np.float32) * 0.1 * SCALE)
            pycolmap.DepthMap.from_array(z, 0.0, float(z.max())).write(str(root / "depth" / f"{name}.geometric.bin"))
    (root / "sparse").mkdir()
    rec.write_binary(str(root / "sparse"))
    mocap = markers_mocap(cams[ims[0]], smk[ims[0]])      # static markers: the same in every view of a scene
    (root / "mocap.json").write_text(json.dumps({"frame": "world", "radius": 6.0,
                                                 "scenes": {"0": [p.tolist() for p in mocap]}}))
    (root / "transform.json").write_text(json.dumps({"scale": SCALE, "rotation": R_CM.tolist(),
                                                     "translation": T_CM.tolist()}))
    return {"K": K, "W": W, "H": H, "cam": cam, "names": [f"frame_{int(i):04d}.png" for i in ims],
            "mocap": np.array(mocap), "smk": smk, "cams": cams}


def _psnr(a, b):
    mse = ((a.astype(float) - b.astype(float))[BORDER:-BORDER, BORDER:-BORDER] ** 2).mean()
    return 10 * np.log10(255 ** 2 / mse)


def _run(root, out="out", **kw):
    args = dict(depth=root / "depth", progress=False)
    args.update(kw)
    if "observations" not in args:
        args.setdefault("transform", root / "transform.json")
    return capture_dataset(root / "sparse", root / "images", root / out, root / "mocap.json", **args)


def test_given_transform_undistorts_to_the_render_camera_and_masks_match_exact_masks(tiny_dataset_320, tmp_path):
    """--new-camera same: the undistorted camera IS the render's pinhole, so every pixel is comparable."""
    ds, root = tiny_dataset_320, tmp_path / "cap"
    info = build_capture(ds, root, depth_kind="png")
    rec = _run(root, new_camera="same", input_depth_scale=0.1)
    assert rec["made"] and rec["similarity"]["source"] == "given" and len(rec["images"]) == 2
    out = root / "out"
    assert validate(out).problems == []          # one camera: a valid BOP dataset as written
    cam = json.loads((out / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (info["W"], info["H"]) and cam["depth_scale"] == 0.1
    K_out = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])
    assert np.abs(K_out - info["K"]).max() < 1e-9
    sd, od = ds / "train_pbr" / "000000", out / "train_pbr" / "000000"
    sc = json.loads((od / "scene_camera.json").read_text())
    assert json.loads((od / "scene_gt.json").read_text()) == {"0": [], "1": []}
    world = np.array(json.loads((out / "markers_world.json").read_text())["scenes"]["0"])
    # the output world is COLMAP's in mm: x = R_CM R_MW x_render + (R_CM T_MW + T_CM / SCALE)
    Rw, bw = R_CM @ R_MW, R_CM @ T_MW + T_CM / SCALE
    for i, name in zip(sorted(info["cams"], key=int), info["names"]):
        R = np.array(sc[i]["cam_R_w2c"]).reshape(3, 3)
        t = np.array(sc[i]["cam_t_w2c"])
        assert np.abs(np.array(sc[i]["cam_K"]).reshape(3, 3) - info["K"]).max() < 1e-9
        assert np.abs(R @ Rw - np.array(info["cams"][i]["cam_R_w2c"]).reshape(3, 3)).max() < 1e-9
        assert np.abs(R @ bw + t - np.array(info["cams"][i]["cam_t_w2c"])).max() < 1e-6        # mm
        exact = np.array([m["center_cam"] for m in info["smk"][i]["marker"]])
        assert np.abs(world @ R.T + t - exact).max() < 1e-6                                 # mm
        # the images are undistorted: they match the pinhole render again, the distorted input did not
        # (measured: 30.2 dB against 26.0 dB for the realistic room of tiny.yaml, over 5 dB apart in the
        # high-contrast randomised one; the gain depends on the room's texture, not on the machine)
        render = cv2.imread(str(sd / "rgb_marker" / f"{int(i):06d}.png"))
        undist = cv2.imread(str(od / "rgb" / f"{int(i):06d}.png"))
        dist = cv2.imread(str(root / "images" / name))
        assert _psnr(undist, render) > 25 and _psnr(undist, render) > _psnr(dist, render) + 3, \
            (_psnr(undist, render), _psnr(dist, render))
        d_out = cv2.imread(str(od / "depth" / f"{int(i):06d}.png"), cv2.IMREAD_UNCHANGED)
        d_ref = cv2.imread(str(sd / "depth_marker" / f"{int(i):06d}.png"), cv2.IMREAD_UNCHANGED)
        assert (d_out == d_ref)[BORDER:-BORDER, BORDER:-BORDER].mean() > 0.8   # nearest twice: edges move
    make_masks(out, markers_file=out / "markers_world.json", progress=False)
    ious = []
    for i in sorted(info["cams"], key=int):
        m0 = read_mask(od / "mask_marker_proj" / f"{int(i):06d}.png")
        exact = read_mask(sd / "mask_marker" / f"{int(i):06d}.png")
        assert exact[BORDER:-BORDER, BORDER:-BORDER].sum() > 50
        ious.append(iou(interior(m0), interior(exact)))
    print("M0 IoU per image vs the exact marker masks (given transform, same camera):", ious)
    # Geometry is exact here (same K, poses to 1e-6 mm): only the visibility test reads resampled depth,
    # whose nearest-neighbour round trip moves depth edges by a pixel; 0.95 leaves room for that.
    assert min(ious) >= 0.95
    # a rerun with the same options and inputs does nothing
    before = {p: p.stat().st_mtime_ns for p in od.rglob("*") if p.is_file()}
    assert _run(root, new_camera="same", input_depth_scale=0.1)["made"] is False
    assert {p: p.stat().st_mtime_ns for p in od.rglob("*") if p.is_file()} == before
    # and the inpainting stage reads the capture
    from conftest import datagen
    datagen("inpaint", out, "--backend", "telea", "--no-progress")
    assert (od / "rgb_inpaint" / "000000.png").is_file()


def _observations(info, noise_px, seed=0):
    """Marker centres seen in the distorted images (OpenCV pixel convention), with detector noise."""
    rng = np.random.default_rng(seed)
    obs = {}
    for i, name in zip(sorted(info["cams"], key=int), info["names"]):
        obs[name] = {}
        for j, m in enumerate(info["smk"][i]["marker"]):
            if m["visible"] and m["px_count"] >= 10:
                uv = np.asarray(info["cam"].img_from_cam(np.array([m["center_cam"]], float))).reshape(2) - 0.5
                obs[name][str(j)] = (uv + rng.normal(0, noise_px, 2)).tolist()
    return obs


def render_pixels(cam, Kr, Wr, Hr):
    """For each pixel of the written pinhole camera (camera.json), the render pixel of the same ray
    (both are pinhole with the same rotation: an affine map), rounded, and whether it lies in the render."""
    gx, gy = np.meshgrid(np.arange(cam["width"]), np.arange(cam["height"]))
    ur = Kr[0, 0] * (gx - cam["cx"]) / cam["fx"] + Kr[0, 2]
    vr = Kr[1, 1] * (gy - cam["cy"]) / cam["fy"] + Kr[1, 2]
    ui, vi = np.rint(ur).astype(int), np.rint(vr).astype(int)
    return ur, vr, ui, vi, (ui >= 0) & (ui < Wr) & (vi >= 0) & (vi < Hr)


def m0_against_exact(od, im_id, sd, render_id, ur, vr, ui, vi, inside) -> float:
    """IoU of the capture's M0 with the render's exact marker mask resampled to the capture camera
    (nearest), after checking marker by marker, without resampling, that each exact marker blob
    (mask_marker_id, >= 20 px, clear of both images' borders) has an M0 blob whose centroid, taken back to render
    pixels, lies within 1 px of it: the fit from 0.3 px observations in two views moves projections by
    up to 0.55 px (measured); a 20+ px blob's centroid adds ~0.2."""
    m0 = interior(read_mask(od / "mask_marker_proj" / f"{im_id:06d}.png"))
    exact = read_mask(sd / "mask_marker" / f"{render_id:06d}.png")
    ex = np.zeros_like(m0)
    ex[inside] = exact[vi[inside], ui[inside]]
    ex = interior(ex)
    ids = cv2.imread(str(sd / "mask_marker_id" / f"{render_id:06d}.png"), cv2.IMREAD_UNCHANGED)
    n, lab = cv2.connectedComponents(m0.astype(np.uint8))
    blobs = [np.array([ur[lab == k].mean(), vr[lab == k].mean()]) for k in range(1, n)]
    checked = 0
    seen = interior(np.ones_like(m0))          # the render pixels the capture image's interior sees
    lo, hi = (ur[seen].min(), vr[seen].min()), (ur[seen].max(), vr[seen].max())
    for mid in np.unique(ids[ids > 0]):
        ys, xs = np.nonzero(ids == mid)
        if len(xs) < 20 or not interior(ids == mid).all() == (ids == mid).all() or \
                xs.min() < lo[0] or ys.min() < lo[1] or xs.max() > hi[0] or ys.max() > hi[1]:
            continue
        c = np.array([xs.mean(), ys.mean()])
        assert min(np.linalg.norm(b - c) for b in blobs) < 1.0, (mid, c, blobs)
        checked += 1
    assert checked >= 3
    # the same marker area (15 % covers the half-pixel edge moves of nearest resampling)
    assert 0.85 < m0.sum() / ex.sum() < 1.15
    return iou(m0, ex)


def test_fitted_transform_colmap_camera_and_colmap_depth_maps(tiny_dataset_320, tmp_path):
    """--observations (0.3 px noise) + COLMAP .bin depth + COLMAP's own undistorted camera."""
    ds, root = tiny_dataset_320, tmp_path / "cap"
    info = build_capture(ds, root, depth_kind="bin")
    (root / "obs.json").write_text(json.dumps({"images": _observations(info, 0.3)}))
    rec = _run(root, observations=root / "obs.json")
    sim = rec["similarity"]
    assert sim["source"] == "fitted" and len(sim["fit"]["markers"]) >= 4 and sim["fit"]["rms_mm"] < 2
    assert abs(sim["scale"] / SCALE - 1) < 0.02
    dR = np.array(sim["rotation"]) @ R_CM.T
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 1.0
    out = root / "out"
    assert json.loads((out / "similarity.json").read_text())["scale"] == sim["scale"]   # reusable as --transform
    # COLMAP's pinhole: pycolmap.undistort_camera of the input camera, in BOP's pixel convention
    u = pycolmap.undistort_camera(pycolmap.UndistortCameraOptions(), info["cam"])
    cam = json.loads((out / "camera.json").read_text())
    assert (cam["width"], cam["height"]) == (u.width, u.height) != (info["W"], info["H"])
    fx, fy, cx, cy = u.params
    assert np.allclose([cam["fx"], cam["fy"], cam["cx"], cam["cy"]], [fx, fy, cx - 0.5, cy - 0.5], atol=1e-9)
    make_masks(out, markers_file=out / "markers_world.json", progress=False)
    sd, od = ds / "train_pbr" / "000000", out / "train_pbr" / "000000"
    ur, vr, ui, vi, inside = render_pixels(cam, info["K"], info["W"], info["H"])
    ious = []
    for i in sorted(info["cams"], key=int):
        ious.append(m0_against_exact(od, int(i), sd, int(i), ur, vr, ui, vi, inside))
        # COLMAP depth (COLMAP units) came out in mm through the fitted scale
        d_out = cv2.imread(str(od / "depth" / f"{int(i):06d}.png"), cv2.IMREAD_UNCHANGED) * 0.1
        d_ref = cv2.imread(str(sd / "depth_marker" / f"{int(i):06d}.png"), cv2.IMREAD_UNCHANGED) * 0.1
        ok = inside & (d_out > 0)
        rel = np.abs(d_out[ok] - d_ref[vi[ok], ui[ok]]) / d_ref[vi[ok], ui[ok]]
        assert np.median(rel) < 0.02
    print("M0 IoU per image vs the exact marker masks resampled to COLMAP's camera (fitted transform):", ious)
    # COLMAP's camera puts its pixel grid 0.69 px off the render's (cx 172.39 vs 162.70); resampling the
    # exact mask to it by nearest neighbour moves every edge of 15-50 px markers by up to half a pixel,
    # which alone costs about 0.2 of IoU (measured 0.72 and 0.84); the centroid check above is the
    # sub-pixel one.
    assert min(ious) >= 0.6


# One camera per image, as a COLMAP model of photos from different devices or zooms: different sizes,
# intrinsics and distortion models (COLMAP's pixel convention: principal points at pixel edges).
MIXED = [("PINHOLE", 296, 222, [330.0, 327.0, 149.0, 112.0]),
         ("OPENCV", 320, 240, None),                               # the render's K with DIST
         ("SIMPLE_RADIAL", 336, 252, [318.0, 170.0, 125.0, 0.06]),
         ("OPENCV_FISHEYE", 304, 228, [312.0, 314.0, 151.0, 113.5, 0.03, -0.01, 0.0, 0.0])]


def build_mixed_capture(ds, root):
    """The four views of the render (two scenes of two) as one COLMAP model with a camera each (MIXED),
    images distorted by their camera, depth PNGs, and each view's markers as per-image mocap markers
    (the two scenes hold different markers)."""
    (root / "images").mkdir(parents=True)
    (root / "depth").mkdir()
    rec = pycolmap.Reconstruction()
    views, markers = [], {}
    for cid, (model, W, H, params) in enumerate(MIXED, start=1):
        sid, i = divmod(cid - 1, 2)
        sd = ds / "train_pbr" / f"{sid:06d}"
        cams = json.loads((sd / "scene_camera.json").read_text())
        smk = json.loads((sd / "scene_markers.json").read_text())
        K = np.array(cams[str(i)]["cam_K"]).reshape(3, 3)
        cam = pycolmap.Camera.create_from_model_name(cid, model, 300.0, W, H)
        cam.params = params or [K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, *DIST]
        rec.add_camera_with_trivial_rig(cam)
        name = f"cam{cid}_{model.lower()}.png"
        rec.add_image_with_trivial_frame(pycolmap.Image(name=name, camera_id=cid, image_id=cid),
                                         colmap_pose(cams[str(i)]))
        mx, my = distortion_maps(cam, K)
        rgb = cv2.imread(str(sd / "rgb_marker" / f"{i:06d}.png"))
        cv2.imwrite(str(root / "images" / name), cv2.remap(rgb, mx, my, cv2.INTER_LINEAR,
                                                           borderMode=cv2.BORDER_REPLICATE))
        d = cv2.imread(str(sd / "depth_marker" / f"{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        cv2.imwrite(str(root / "depth" / name), cv2.remap(d, mx, my, cv2.INTER_NEAREST,
                                                          borderMode=cv2.BORDER_CONSTANT, borderValue=0))
        markers[name] = [p.tolist() for p in markers_mocap(cams[str(i)], smk[str(i)])]
        views.append({"sd": sd, "i": i, "cam": cam, "name": name, "K": K, "entry": cams[str(i)],
                      "exact_cam": np.array([m["center_cam"] for m in smk[str(i)]["marker"]])})
    (root / "sparse").mkdir()
    rec.write_binary(str(root / "sparse"))
    (root / "mocap.json").write_text(json.dumps({"frame": "world", "radius": 6.0, "images": markers}))
    (root / "transform.json").write_text(json.dumps({"scale": SCALE, "rotation": R_CM.tolist(),
                                                     "translation": T_CM.tolist()}))
    return views


def test_cameras_of_different_sizes_and_models_give_one_common_camera(tiny_dataset_320, tmp_path):
    """A model with one camera per image (PINHOLE, OPENCV, SIMPLE_RADIAL, OPENCV_FISHEYE, four sizes):
    by default every image is resampled to one common pinhole camera, the capture validates, its poses
    put each view's markers where the render had them, M0 lies on the exact masks, and masks, inpaint
    and variants (II, III) run on it."""
    from conftest import datagen
    ds, root = tiny_dataset_320, tmp_path / "cap"
    views = build_mixed_capture(ds, root)
    rec = _run(root, input_depth_scale=0.1)
    assert rec["options"]["new_camera"] == "auto" and rec["new_camera"] == "common"
    out = root / "out"
    od = out / "train_pbr" / "000000"
    assert validate(out).problems == []
    cam = json.loads((out / "camera.json").read_text())
    K = np.array([[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])
    # the common camera: the largest focal length of the cameras (330, PINHOLE), and a field of view inside
    # every camera's (COLMAP's no-blank choice of each): no image has a blank border
    assert cam["fx"] == 330.0 and cam["fy"] == 327.0
    assert all(c["blank_fraction"] == 0.0 for c in rec["cameras"].values()), rec["cameras"]
    sc = json.loads((od / "scene_camera.json").read_text())
    world = json.loads((out / "markers_world.json").read_text())["images"]
    for im_id, v in enumerate(views):           # image ids follow the names: cam1, cam2, ...
        rgb = cv2.imread(str(od / "rgb" / f"{im_id:06d}.png"))
        assert rgb.shape[:2] == (cam["height"], cam["width"])
        assert (rgb.max(2) == 0).mean() < 0.001                       # no blank (black) border
        c = sc[str(im_id)]
        assert np.array_equal(np.array(c["cam_K"]).reshape(3, 3), K)
        # the poses and markers are exact: each view's markers land in its camera where the render had them
        R, t = np.array(c["cam_R_w2c"]).reshape(3, 3), np.array(c["cam_t_w2c"])
        assert np.abs(np.array(world[f"0/{im_id}"]) @ R.T + t - v["exact_cam"]).max() < 1e-6       # mm
        assert np.abs(R @ R_CM @ R_MW - np.array(v["entry"]["cam_R_w2c"]).reshape(3, 3)).max() < 1e-9
    make_masks(out, markers_file=out / "markers_world.json", progress=False)
    ious = []
    for im_id, v in enumerate(views):
        ur, vr, ui, vi, inside = render_pixels(cam, v["K"], 320, 240)
        assert inside.all()                  # the common camera sees only what the render saw
        ious.append(m0_against_exact(od, im_id, v["sd"], v["i"], ur, vr, ui, vi, inside))
    print("M0 IoU per image vs the exact marker masks resampled to the common camera:", ious)
    # as in the fitted-transform test: the common camera's pixel grid is another than the render's
    # (focal 330 vs 300), and nearest resampling of the exact mask costs about 0.2 of IoU on 15-50 px
    # markers; the centroid check in m0_against_exact is the sub-pixel one
    assert min(ious) >= 0.6
    datagen("inpaint", out, "--backend", "telea", "--no-progress")
    assert sorted(p.name for p in (od / "rgb_inpaint").iterdir()) == [f"{i:06d}.png" for i in range(len(views))]
    assert validate(out).problems == []
    # variants: a capture gives II (as captured) and III (inpainted), both valid BOP datasets
    from datagen.variants import build_variants
    summary = build_variants(out, tmp_path / "V", inpaint_backend="telea", progress=False)
    assert list(summary["variants"]) == ["II", "III"]
    for v, src in (("II", "rgb"), ("III", "rgb_inpaint")):
        assert validate(tmp_path / "V" / v).problems == []
        for i in range(len(views)):
            got = tmp_path / "V" / v / "train_pbr" / "000000" / "rgb" / f"{i:06d}.png"
            assert got.read_bytes() == (od / src / f"{i:06d}.png").read_bytes()
    _error(lambda: build_variants(out, tmp_path / "V1", variants=["I"], progress=False), "capture",
           "--variants II,III")
    # --blank-pixels widens the common view as far as no image gets more than that fraction blank
    wide = _run(root, "wide", input_depth_scale=0.1, blank_pixels=0.05)
    fractions = [c["blank_fraction"] for c in wide["cameras"].values()]
    print("blank fractions with --blank-pixels 0.05:", fractions)
    wcam = json.loads((root / "wide" / "camera.json").read_text())
    assert max(fractions) <= 0.05 and max(fractions) > 0
    assert wcam["width"] > cam["width"] and wcam["height"] > cam["height"] and wcam["fx"] == cam["fx"]
    assert validate(root / "wide").problems == []
    # --new-camera colmap keeps each camera's own size: refused, naming the fix
    _error(lambda: _run(root, "colmap_out", new_camera="colmap"), root / "sparse" / "cameras.bin",
           "4 sizes", "--new-camera common")
    # a dataset whose images differ in size: validate says so first, and what to do
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    p = bad / "train_pbr" / "000000" / "rgb" / "000001.png"
    cv2.imwrite(str(p), cv2.resize(cv2.imread(str(p)), (cam["width"] + 3, cam["height"])))
    problems = validate(bad).problems
    assert "2 different sizes" in problems[0] and "--new-camera common" in problems[0] and str(p) in problems[0]
    assert any(q.startswith(str(p)) and "camera.json says" in q for q in problems[1:])


def _model_with(root, name, camera_model="OPENCV", images=True):
    """A copy of the test's model with another camera model or without images."""
    src = pycolmap.Reconstruction(str(root / "sparse"))
    rec = pycolmap.Reconstruction()
    c = src.cameras[1]
    cam = pycolmap.Camera.create_from_model_name(1, camera_model, float(c.focal_length_x), c.width, c.height)
    if camera_model == "OPENCV":
        cam.params = c.params
    rec.add_camera_with_trivial_rig(cam)
    if images:
        for iid, im in src.images.items():
            rec.add_image_with_trivial_frame(pycolmap.Image(name=im.name, camera_id=1, image_id=iid),
                                             im.cam_from_world())
    (root / name).mkdir()
    rec.write_binary(str(root / name))
    return root / name


def _error(fn, *needles):
    with pytest.raises(DatagenError) as e:
        fn()
    msg = str(e.value)
    for n in needles:
        assert str(n) in msg, (n, msg)
    return msg


def test_bad_input_names_the_file_and_field(tiny_dataset_320, tmp_path):
    root = tmp_path / "cap"
    info = build_capture(tiny_dataset_320, root, depth_kind="png")
    out = root / "out"
    run = lambda model="sparse", **kw: capture_dataset(root / model, root / "images", out, root / "mocap.json",  # noqa
                                                       **{"transform": root / "transform.json",
                                                          "depth": root / "depth", "progress": False, **kw})
    # a COLMAP model with no images
    _model_with(root, "noimages", images=False)
    _error(lambda: run("noimages"), root / "noimages" / "images.bin", "no images", "field 'images'")
    # a camera model pycolmap cannot undistort (not perspective)
    _model_with(root, "equirect", camera_model="EQUIRECTANGULAR")
    _error(lambda: run("equirect"), root / "equirect" / "cameras.bin", "EQUIRECTANGULAR", "camera 1",
           "cannot be undistorted")
    # a capture image missing on disk
    moved = root / "moved.png"
    shutil.move(root / "images" / info["names"][1], moved)
    _error(lambda: run(), root / "images" / info["names"][1], "missing on disk", "field 'name'",
           root / "sparse" / "images.bin")
    shutil.move(moved, root / "images" / info["names"][1])
    # a transform that puts the markers behind every camera: the right rotation and scale, but the
    # markers' centroid sent 3 m behind the cameras
    rec = pycolmap.Reconstruction(str(root / "sparse"))
    ims = list(rec.images.values())
    centres = np.array([im.projection_center() for im in ims])
    views = np.array([im.viewing_direction() for im in ims])
    behind = centres.mean(0) - 3.0 * views.mean(0) / np.linalg.norm(views.mean(0))
    t_bad = behind - SCALE * R_CM @ info["mocap"].mean(0)
    pc = SCALE * info["mocap"] @ R_CM.T + t_bad
    for im in ims:      # the precondition: really behind every camera
        T = np.asarray(im.cam_from_world().matrix())
        assert (pc @ T[:, :3].T + T[:, 3])[:, 2].max() < 0
    bad = root / "behind.json"
    bad.write_text(json.dumps({"scale": SCALE, "rotation": R_CM.tolist(), "translation": t_bad.tolist()}))
    _error(lambda: run(transform=bad), bad, "'rotation'", "'translation'", "behind every camera",
           root / "mocap.json")
    # malformed transforms
    for body, needles in [({"scale": SCALE, "rotation": R_CM.tolist()}, ["field 'translation' missing"]),
                          ({"scale": -1, "rotation": R_CM.tolist(), "translation": [0, 0, 0]}, ["field 'scale'"]),
                          ({"scale": SCALE, "rotation": (2 * R_CM).tolist(), "translation": [0, 0, 0]},
                           ["field 'rotation'", "not a rotation"])]:
        f = root / "t.json"
        f.write_text(json.dumps(body))
        _error(lambda: run(transform=f), f, *needles)
    # too few observations to fit
    obs = _observations(info, 0.0)
    two = {name: dict(list(per.items())[:2]) for name, per in obs.items()}
    (root / "few.json").write_text(json.dumps({"images": two}))
    _error(lambda: run(transform=None, observations=root / "few.json"), root / "few.json", "3 or more")
    # an unknown image in the observations
    (root / "unk.json").write_text(json.dumps({"images": {"nope.png": {"0": [1, 2]}}}))
    _error(lambda: run(transform=None, observations=root / "unk.json"), "images' key 'nope.png'")
    # object-frame markers are not a motion-capture export
    (root / "obj.json").write_text(json.dumps({"frame": "object", "objects": {"1": [[0, 0, 0]]}}))
    _error(lambda: capture_dataset(root / "sparse", root / "images", out, root / "obj.json",
                                   transform=root / "transform.json", progress=False), "field 'frame'")
    # depth maps missing
    os.unlink(root / "depth" / info["names"][0])
    _error(lambda: run(), root / "depth", info["names"][0], "no depth map")
    assert not out.exists(), "nothing is written for bad input"
    # an existing folder that is not a capture is never overwritten
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    _error(lambda: run(depth=None), out, "not written by `datagen capture`")
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_cli_parser(tiny_dataset_320, tmp_path, capsys):
    root = tmp_path / "cap"
    build_capture(tiny_dataset_320, root)
    p = build_parser()  # the real CLI, which registers capture through add_parser
    assert "example:\n  datagen capture" in p._subparsers._group_actions[0].choices["capture"].format_help()
    a = p.parse_args(["capture", str(root / "sparse"), "--images", str(root / "images"), "--out", str(root / "o"),
                      "--markers", str(root / "mocap.json"), "--transform", str(root / "transform.json"),
                      "--no-progress"])
    assert a.func(a) == 0
    text = capsys.readouterr().out
    assert "2 images" in text and "datagen masks" in text
    # no --depth: depth/ is all 0 (no depth), so masks keep every projected marker pixel
    d = cv2.imread(str(root / "o" / "train_pbr" / "000000" / "depth" / "000000.png"), cv2.IMREAD_UNCHANGED)
    assert d.dtype == np.uint16 and not d.any()
    # moving markers: per-image entries keyed by COLMAP image name; other options rebuild the capture
    info = json.loads((root / "mocap.json").read_text())
    names = sorted(q.name for q in (root / "images").iterdir())
    (root / "moving.json").write_text(json.dumps({"frame": "world", "radius": 6.0,
                                                  "images": {names[1]: info["scenes"]["0"][:3]}}))
    rec = capture_dataset(root / "sparse", root / "images", root / "o", root / "moving.json",
                          transform=root / "transform.json", new_camera="same", progress=False)
    assert rec["made"] and rec["options"]["new_camera"] == "same"
    mk = json.loads((root / "o" / "markers_world.json").read_text())
    assert list(mk["images"]) == ["0/1"] and len(mk["images"]["0/1"]) == 3 and "scenes" not in mk
    with pytest.raises(SystemExit):   # --transform and --observations exclude each other
        p.parse_args(["capture", "m", "--images", "i", "--out", "o", "--markers", "k", "--transform", "t",
                      "--observations", "x"])
