"""`datagen export` for GDR-Net / GDRNPP / ZebraPose: targets checked against the posed models, and
the exported folders read the way those trainers' loaders read them (paths, keys, dtypes)."""
from __future__ import annotations

import ast
import importlib.util
import json
import os
import pickle
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from conftest import TINY, datagen
from helpers import read_mask, scenes

from datagen.errors import DatagenError
from datagen.pose.evaluate import evaluate_files
from datagen.export.layout import export_dataset
from datagen.export.surface import farthest_points, fps_entry, dense_vertices, surface_codes

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def src(tiny_dataset, tmp_path_factory) -> Path:
    """The tiny training set (hardlinked) plus a one-scene markerless test split."""
    d = tmp_path_factory.mktemp("export_src") / "ds"
    shutil.copytree(tiny_dataset, d, copy_function=os.link)
    datagen("render", TINY, "--out", d, "--split", "test", "--seed", "99", "--scenes", "1", "--resolution",
            "160x120", "--no-progress")
    return d


@pytest.fixture(scope="module")
def exports(src, tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("exports")
    out = {}
    for trainer in ("gdrnet", "gdrnpp", "zebrapose"):
        out[trainer] = root / trainer
        datagen("export", src, "--for", trainer, "--out", out[trainer], "--name", "dgtiny", "--no-progress")
    return out


def _gt(scene: Path):
    return (json.loads((scene / f).read_text()) for f in ("scene_gt.json", "scene_camera.json", "scene_gt_info.json"))


def _instances(ds: Path, split: str = "train_pbr"):
    for sd in scenes(ds, split):
        gt, cams, info = _gt(sd)
        for k in sorted(gt, key=int):
            K = np.array(cams[k]["cam_K"], float).reshape(3, 3)
            for i, inst in enumerate(gt[k]):
                R = np.array(inst["cam_R_m2c"], float).reshape(3, 3)
                yield sd, int(k), i, inst["obj_id"], K, R, np.array(inst["cam_t_m2c"], float), info[k][i]


def _mesh(ds: Path, oid: int) -> trimesh.Trimesh:
    return trimesh.load(ds / "models" / f"obj_{oid:06d}.ply", process=False, force="mesh")


def test_xyz_maps_lie_on_the_model_and_reproject_to_their_pixels(exports):
    ds = exports["gdrnet"]
    H, W = 120, 160
    checked = 0
    for sd, im, i, oid, K, R, t, info in _instances(ds):
        rec = pickle.loads((ds / "train_pbr" / "xyz_crop" / sd.name / f"{im:06d}_{i:06d}-xyz.pkl").read_bytes())
        assert set(rec) == {"xyz_crop", "xyxy"} and rec["xyz_crop"].dtype == np.float16
        x1, y1, x2, y2 = rec["xyxy"]  # inclusive, as GDR-Net's loader pastes it
        assert rec["xyz_crop"].shape == (y2 - y1 + 1, x2 - x1 + 1, 3)
        xyz = np.zeros((H, W, 3), np.float32)
        xyz[y1:y2 + 1, x1:x2 + 1] = rec["xyz_crop"]
        obj = (xyz != 0).any(2)
        full = read_mask(sd / "mask" / f"{im:06d}_{i:06d}.png")
        if full.sum() < 100:
            continue
        iou = (obj & full).sum() / (obj | full).sum()
        assert iou > 0.97, (sd, im, i, iou)  # the full (amodal) silhouette, as the rendered mask
        ys, xs = np.nonzero(obj)
        pts = xyz[ys, xs].astype(float) * 1000.0
        _, dist, _ = trimesh.proximity.closest_point(_mesh(ds, oid), pts)
        assert np.median(dist) <= 1.0, np.median(dist)
        uv = (pts @ R.T + t) @ K.T
        uv = uv[:, :2] / uv[:, 2:3]
        err = np.linalg.norm(uv - np.stack([xs, ys], 1), axis=1)
        assert np.median(err) <= 0.5, np.median(err)
        checked += 1
    assert checked >= 4


def test_fps_points_on_the_model_spread_and_deterministic(exports):
    ds = exports["gdrnet"]
    fps = pickle.loads((ds / "models" / "fps_points.pkl").read_bytes())
    info = json.loads((ds / "models" / "models_info.json").read_text())
    assert set(fps) == set(info)
    for key, entry in fps.items():
        mesh = _mesh(ds, int(key))
        pts = entry["fps64_and_center"]
        assert pts.shape == (65, 3)
        assert np.allclose(pts[-1], np.asarray(mesh.vertices).mean(0) / 1000.0, atol=1e-6)
        _, dist, _ = trimesh.proximity.closest_point(mesh, pts[:-1] * 1000.0)
        assert dist.max() < 0.01  # on the surface (mm)
        d = np.linalg.norm(pts[:-1, None] - pts[None, :-1], axis=2) * 1000.0
        np.fill_diagonal(d, np.inf)
        # 64 evenly spread points on a surface of area A are ~sqrt(A / 64) apart; FPS keeps them above half that
        assert d.min() > 0.5 * np.sqrt(mesh.area / 64), (key, d.min())
        assert np.array_equal(entry["fps8_and_center"][:-1], pts[:8])
    m = trimesh.creation.box((40, 60, 80))
    v, _ = dense_vertices(m, 5000)
    a, b = fps_entry(v, m.vertices, (8, 64)), fps_entry(v, m.vertices, (8, 64))
    assert all(np.array_equal(a[k], b[k]) for k in a)
    assert len(farthest_points(v, 10)) == 10


def test_surface_codes_match_the_nearest_coded_vertex(exports, src):
    ds = exports["zebrapose"]
    gdir = ds / "models_GT_color"
    checked = 0
    coded = {}
    for sd, im, i, oid, K, R, t, info in _instances(ds):
        if oid not in coded:
            lines = (gdir / f"Class_CorresPoint{oid:06d}.txt").read_text().splitlines()
            assert lines[0] == "65536 2 16" and len(lines) == 65537
            centres = np.array([[float(x) for x in ln.split()[1:]] for ln in lines[1:]])
            assert np.isfinite(centres).all()
            cm = trimesh.load(gdir / f"obj_{oid:06d}.ply", process=False, force="mesh")
            c = np.asarray(cm.visual.vertex_colors)[:, :3].astype(np.int64)
            ids = c[:, 0] + (c[:, 1] << 8) + (c[:, 2] << 16)
            assert len(np.unique(ids)) == 65536  # every class has vertices
            coded[oid] = (cKDTree(np.asarray(cm.vertices)), ids, centres)
        img = cv2.imread(str(ds / "train_pbr_GT" / sd.name / f"{im:06d}_{i:06d}.png"))  # as ZebraPose reads it
        assert img is not None and img.dtype == np.uint8 and img.shape == (120, 160, 3)
        cls = (img[..., 0].astype(np.int64) << 16) + (img[..., 1].astype(np.int64) << 8) + img[..., 2]
        full = read_mask(sd / "mask" / f"{im:06d}_{i:06d}.png")
        if full.sum() < 100:
            continue
        # surface point of each pixel, cast here with trimesh's own (non-Embree) ray-triangle intersector
        ys, xs = np.nonzero(cls > 0)
        rays = np.stack([xs, ys, np.ones_like(xs)], 1).astype(float) @ np.linalg.inv(K).T @ R
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        model = _mesh(ds, oid)
        loc, ri, _ = trimesh.ray.ray_triangle.RayMeshIntersector(model).intersects_location(
            np.broadcast_to(-R.T @ t, rays.shape), rays, multiple_hits=False)
        assert len(ri) >= 0.99 * len(xs)  # every coded pixel is on the object
        ys, xs, pts = ys[ri], xs[ri], loc
        tree, ids, centres = coded[oid]
        _, nn = tree.query(pts)
        agree = (cls[ys, xs] == ids[nn]).mean()
        assert agree > 0.999, agree
        xyz = np.zeros((120, 160, 3))
        xyz[ys, xs] = pts / 1000.0
        # the class's correspondence point is within a class size of the pixel's surface point
        gap = np.linalg.norm(centres[cls[ys, xs]] - xyz[ys, xs] * 1000.0, axis=1)
        assert np.median(gap) < 3.0, np.median(gap)
        # the 16 code bits, most significant first, as ZebraPose's encoder splits them
        bits = (cls[ys, xs, None] >> np.arange(15, -1, -1)) & 1
        assert bits.shape[1] == 16 and set(np.unique(bits)) <= {0, 1}
        checked += 1
    assert checked >= 4


def test_surface_code_splits_are_balanced_and_deterministic():
    pts = np.random.default_rng(0).normal(size=(2 ** 10 + 7, 3))
    a, b = surface_codes(pts, bits=10), surface_codes(pts, bits=10)
    assert np.array_equal(a, b)
    counts = np.bincount(a, minlength=1024)
    assert counts.min() >= 1 and counts.max() <= 2
    top = a >> 9  # the first split halves the points along their widest spread
    assert abs(int(top.sum()) - len(pts) // 2) <= 1
    with pytest.raises(ValueError):
        surface_codes(pts[:100], bits=10)


def test_gdrnet_layout_reads_like_its_loaders(exports, src):
    for trainer in ("gdrnet", "gdrnpp"):
        ds = exports[trainer]
        rep = datagen("validate", ds)
        assert "OK" in rep.stdout
        tr = ds / "train_pbr"
        for sd in scenes(ds, "train_pbr"):  # lm_pbr.py: per scene json, rgb .jpg asserted, masks asserted
            gt, cams, info = _gt(sd)
            for k, insts in gt.items():
                im = int(k)
                assert (sd / "rgb" / f"{im:06d}.jpg").is_file()
                assert cv2.imread(str(sd / "rgb" / f"{im:06d}.jpg")).shape == (120, 160, 3)
                assert 1000.0 / cams[k]["depth_scale"] > 0
                for i, inst in enumerate(insts):
                    for d in ("mask", "mask_visib"):
                        assert (sd / d / f"{im:06d}_{i:06d}.png").is_file()
                    assert (tr / "xyz_crop" / sd.name / f"{im:06d}_{i:06d}-xyz.pkl").is_file()
                    assert {"bbox_obj", "bbox_visib", "visib_fract", "px_count_visib"} <= set(info[k][i])
                    assert 1 <= inst["obj_id"] <= 2
        # the BOP test module: targets at the root, png rgb, full GT and masks
        targets = json.loads((ds / "test_targets_bop19.json").read_text())
        assert targets and all((ds / "test" / f"{t['scene_id']:06d}" / "rgb" / f"{t['im_id']:06d}.png").is_file()
                               for t in targets)
        dets = json.loads((ds / "test" / "test_bboxes" / "oracle_dgtiny_test.json").read_text())
        assert set(dets) == {f"{t['scene_id']}/{t['im_id']}" for t in targets}
        for key, lst in dets.items():
            for d in lst:
                assert set(d) == {"obj_id", "bbox_est", "score", "time"} and len(d["bbox_est"]) == 4
        # unchanged files are hardlinks of the source
        a = next((src / "train_pbr").glob("*/depth/*.png"))
        b = ds / a.relative_to(src)
        assert os.stat(a).st_ino == os.stat(b).st_ino
        man = json.loads((ds / "export.json").read_text())
        assert man["disk"]["new_bytes"] < man["disk"]["apparent_bytes"]
        # the generated ref module works where docs/export-and-trainers.md says to put it
        proj = ds.parent / f"proj_{trainer}"
        (proj / "ref").mkdir(parents=True)
        (proj / "datasets" / "BOP_DATASETS").mkdir(parents=True)
        os.symlink(ds, proj / "datasets" / "BOP_DATASETS" / "dgtiny")
        shutil.copy(ds / trainer / "ref_dgtiny.py", proj / "ref" / "dgtiny.py")
        spec = importlib.util.spec_from_file_location("dgtiny", proj / "ref" / "dgtiny.py")
        ref = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(ref)
        info = ref.get_models_info()
        assert sorted(ref.id2obj) == [1, 2] and ref.obj2id[ref.objects[0]] == 1
        assert np.allclose(ref.diameters * 1000, [info["1"]["diameter"], info["2"]["diameter"]])
        cam = json.loads((ds / "camera.json").read_text())
        assert (ref.width, ref.height) == (cam["width"], cam["height"])
        assert np.allclose(ref.camera_matrix, [[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]])
        assert "fps64_and_center" in ref.get_fps_points()["2"]
        assert ref.sym_obj_ids == [2]  # the can
        assert ref.train_pbr_scenes == [int(s.name) for s in scenes(ds, "train_pbr")]
        mod = ast.parse((ds / trainer / "dgtiny_datagen.py").read_text())
        names = {n.name for n in mod.body if isinstance(n, (ast.FunctionDef, ast.ClassDef))}
        assert {"register_with_name_cfg", "get_available_datasets", "PBRDataset", "TestDataset"} <= names


def _patch_sections(text: str) -> dict[str, list[tuple[int, list[str]]]]:
    """{path: [(old start, hunk lines)]} of a unified diff, each hunk's counts checked against its header."""
    files: dict[str, list] = {}
    path, lines = None, text.splitlines()
    i = 0
    while i < len(lines):
        ln = lines[i]
        if ln.startswith("diff --git a/"):
            path = ln.split(" b/", 1)[1]
            files[path] = []
        elif ln.startswith("@@ "):
            old, new = ln.split(" ")[1:3]
            o_start, o_n = map(int, old[1:].split(","))
            n_n = int(new[1:].split(",")[1])
            body = []
            while len([b for b in body if b[0] in " -"]) < o_n or len([b for b in body if b[0] in " +"]) < n_n:
                i += 1
                body.append(lines[i])
            assert all(b and b[0] in " +" for b in body), f"{path}: only insertions and context expected"
            assert len([b for b in body if b[0] == " "]) == o_n and len(body) == n_n, f"{path}: hunk counts"
            files[path].append((o_start, body))
        i += 1
    return files


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_gdrn_patch_is_well_formed_applies_stacks_and_reverts(exports, tmp_path):
    """Their files are not here: the files the patch edits are stood in by their anchor lines (the hunks'
    context) between filler lines, which is all `git apply` matches."""
    import subprocess

    def git_apply(tree, patch, *opts):
        return subprocess.run(["git", "apply", *opts, str(patch)], cwd=tree, capture_output=True, text=True)

    for trainer in ("gdrnet", "gdrnpp"):
        ds = exports[trainer]
        patch = ds / trainer / "dgtiny.patch"
        text = patch.read_text()
        howto = (ds / "TRAINING.md").read_text()
        assert f"git apply --verbose $EXPORT/{trainer}/dgtiny.patch" in howto
        assert "NUM_CLASSES=2" in howto and 'VAL.DATASET_NAME="dgtiny"' in howto and ".cache" in howto
        sections = _patch_sections(text)
        new = {p: h for p, h in sections.items() if h and h[0][0] == 0}
        assert set(new) == {"ref/dgtiny.py", "core/gdrn_modeling/datasets/dgtiny_datagen.py",
                            "configs/gdrn/dgtiny/dgtiny.py"}
        for p, src in [("ref/dgtiny.py", "ref_dgtiny.py"), ("core/gdrn_modeling/datasets/dgtiny_datagen.py",
                                                             "dgtiny_datagen.py"), ("configs/gdrn/dgtiny/dgtiny.py",
                                                                                    "config_dgtiny.py")]:
            assert "\n".join(b[1:] for b in new[p][0][1]) + "\n" == (ds / trainer / src).read_text()
            ast.parse((ds / trainer / src).read_text())
        cfg: dict = {}
        exec((ds / trainer / "config_dgtiny.py").read_text(), cfg)  # mmcv reads a config file by running it
        heads = cfg["MODEL"]["POSE_NET"] if trainer == "gdrnpp" else cfg["MODEL"]["CDPN"]["ROT_HEAD"]
        assert heads["NUM_CLASSES"] == 2 and cfg["VAL"]["DATASET_NAME"] == "dgtiny"
        assert cfg["DATASETS"]["TRAIN"] == ("dgtiny_train_pbr",) and cfg["DATASETS"]["TEST"] == ("dgtiny_bop_test",)
        # a stand-in tree: each edited file = filler, anchor, filler, anchor, ...
        tree = tmp_path / trainer
        originals = {}
        for p, hunks in sections.items():
            if p in new:
                continue
            body = []
            for k, (_, h) in enumerate(hunks):
                body += [f"# filler {k}.{j}" for j in range(3)] + [b[1:] for b in h if b[0] == " "]
            originals[p] = "\n".join(body + ["# end"]) + "\n"
            (tree / p).parent.mkdir(parents=True, exist_ok=True)
            (tree / p).write_text(originals[p])
        assert "lib/pysixd/dataset_params.py" in originals
        r = git_apply(tree, patch)
        assert r.returncode == 0, r.stderr
        for p, hunks in sections.items():  # every added line is in place, right above its anchor
            got = (tree / p).read_text()
            for _, h in hunks:
                assert "\n".join(b[1:] for b in h) in got
        # another datagen dataset's patch stacks on top; both come out again, last applied first
        other = tmp_path / f"{trainer}_other.patch"
        other.write_text(text.replace("dgtiny", "dgother"))
        assert git_apply(tree, other).returncode == 0
        assert '"dgtiny": [1, 2]' in (tree / "lib/pysixd/dataset_params.py").read_text()
        assert git_apply(tree, patch).returncode != 0  # applied twice: refused, nothing changed
        for pt in (other, patch):
            r = git_apply(tree, pt, "-R")
            assert r.returncode == 0, r.stderr
        for p, text0 in originals.items():
            assert (tree / p).read_text() == text0
        assert not (tree / "ref" / "dgtiny.py").exists()


def test_gdrn_configs_keep_every_resolution_at_its_own_size(tiny_dataset_320, tmp_path):
    """Their loaders resize each image with detectron2's ResizeShortestEdge(MIN_SIZE, MAX_SIZE) before
    cutting crops, while the exported xyz_crop boxes are in the image's own pixels: the lmo config's
    480/640 scaled a 320x240 export 2x and its visible masks came out empty (zero coordinate losses).
    The exported config must make that resize the identity (scale exactly 1) at 320x240 and 640x480,
    and the ref module and TRAINING.md must say the same size."""
    big = tmp_path / "ds640"
    datagen("render", TINY, "--out", big, "--scenes", "1", "--views", "1", "--resolution", "640x480", "--samples", "1",
            "--no-progress")
    for src, (w, h) in ((tiny_dataset_320, (320, 240)), (big, (640, 480))):
        for trainer in ("gdrnet", "gdrnpp"):
            out = tmp_path / f"{trainer}{w}"
            datagen("export", src, "--for", trainer, "--out", out, "--name", "dgsize", "--no-progress")
            cfg: dict = {}
            exec((out / trainer / "config_dgsize.py").read_text(), cfg)  # as mmcv reads it
            inp = cfg["INPUT"]
            if trainer == "gdrnpp":  # their XYZ_ONLINE=False path reads bbox_obj as corners: AMODAL_CLIP crops miss
                assert cfg["MODEL"]["BBOX_TYPE"] == "VISIB" and cfg["MODEL"]["POSE_NET"]["XYZ_ONLINE"] is False
            assert inp == {"MIN_SIZE_TRAIN": (h,), "MAX_SIZE_TRAIN": w, "MIN_SIZE_TEST": h, "MAX_SIZE_TEST": w}, inp
            for short, longest in ((inp["MIN_SIZE_TRAIN"][0], inp["MAX_SIZE_TRAIN"]),
                                   (inp["MIN_SIZE_TEST"], inp["MAX_SIZE_TEST"])):
                # ResizeShortestEdge: the short side to `short`, unless the long side would pass `longest`
                assert min(short / min(w, h), longest / max(w, h)) == 1.0, (trainer, w, h, inp)
            ref: dict = {"__file__": str(out / trainer / "ref_dgsize.py")}
            exec((out / trainer / "ref_dgsize.py").read_text(), ref)
            assert (ref["width"], ref["height"]) == (w, h)
            md = (out / "TRAINING.md").read_text()
            assert f"`INPUT.MIN_SIZE_TRAIN=({h},)`, `INPUT.MAX_SIZE_TRAIN={w}`" in md and f"{w}x{h} pixels" in md
            assert '"pytorch_lightning==1.7.7" "torchmetrics<0.12"' in md and "lite.wrappers" in md and '"pip<24.1"' in md
            assert "exit 0" in md and '! grep -q "An error has been caught" train_dgsize.log' in md


def test_zebrapose_layout_reads_like_its_loaders(exports):
    ds = exports["zebrapose"]
    assert "OK" in datagen("validate", ds).stdout
    for sd in scenes(ds, "train_pbr"):
        gt, _, _ = _gt(sd)
        for k, insts in gt.items():
            assert (sd / "rgb" / f"{int(k):06d}.png").is_file()  # png first, as bop_io tries
            for i in range(len(insts)):
                assert (ds / "train_pbr_GT" / sd.name / f"{int(k):06d}_{i:06d}.png").is_file()
    ns: dict = {}
    exec((ds / "zebrapose" / "common_dataset_info_dgtiny.py").read_text(), ns)
    assert sorted(ns["dgtiny_obj_name_obj_id"].values()) == [1, 2] and len(ns["dgtiny_symmetry_obj"]) == 1
    cfg = {}
    for line in (ds / "zebrapose" / "exp_dgtiny_BOP.txt").read_text().splitlines():  # their config_parser
        if "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            cfg[k.strip()] = v.strip()
    assert cfg["dataset_name"] == "dgtiny" and int(cfg["divide_number_each_itration"]) ** int(
        cfg["number_of_itration"]) == 65536
    assert (ds / "models_eval" / "models_info.json").is_file()


# lines of ZebraPose 1cb0a1c that its patches anchor to (the real files were checked by hand, see TRAINING.md)
_ZP_INFO_END = ['def get_obj_info(dataset_name):', "    if dataset_name not in ['lmo', 'ycbv', 'tless', 'tudl', "
                "'hb', 'icbin', 'itodd']:", '        raise AssertionError("dataset name unknow")',
                '    return eval("{}_obj_name_obj_id".format(dataset_name)), eval("{}_symmetry_obj".format(dataset_name))']
_ZP_TEST = {60: ["    if len(ids) == 0 or ids.sum() == 0:", "        return np.nan", "    rec = d"],
            282: ["            if success:     ", "                # add icp refinement and replace R_predict, t_predict",
                  "                depth_image = read_depth(test_depth_files[obj_id][batch_idx])",
                  "                if dataset_name == 'ycbv' or dataset_name == 'tless':",
                  "                    depth_image = depth_image * 0.1",
                  "                full_mask = compute_original_mask(Bbox, test_img.shape[0], test_img.shape[1], "
                  "pred_masks[counter])",
                  "                R_refined, t_refined = icp_refiner.refine_poses(t_predict*0.1, R_predict, full_mask, "
                  "depth_image, cam_K.cpu().detach().numpy())",
                  "                R_predict = R_refined", "                t_predict = t_refined*10.",
                  "                t_predict = t_predict.reshape((3,1))", "", "                estimated_Rs.append(R_predict)"]}
_ZP_VIVO = {139: ["    for scene_id in os.listdir(bop_test_folder):", '        current_dir = bop_test_folder+"/"+scene_id']}


def _zp_file(at: dict[int, list[str]], n: int) -> str:
    lines = [f"# line {i}" for i in range(1, n + 1)]
    for start, block in at.items():
        lines[start - 1:start - 1 + len(block)] = block
    return "\n".join(lines) + "\n"


def test_zebrapose_config_and_patches_work_their_way(exports, tmp_path):
    """The keys train.py / test.py read without a default are all set (efficientnet_key, detector: the
    UnboundLocalError and KeyError of a bare config), the paths resolve from their zebrapose/ folder, and the
    patches `git apply` to ZebraPose's lines, stack with another export's, and register the dataset."""
    import subprocess
    ds = exports["zebrapose"]
    text = (ds / "zebrapose" / "exp_dgtiny_BOP.txt").read_text()
    cfg = {}
    for line in text.splitlines():  # their parse_cfg: `key,value = line.split('=')` on every other line
        if line.strip() and not line.startswith("#"):
            k, v = line.split("=")
            cfg[k.strip()] = v.strip()
    needed = ("bop_challange bop_path dataset_name training_data_folder training_data_folder_2 val_folder test_folder "
              "second_dataset_ratio num_workers train_obj_visible_theshold BoundingBox_CropSize_image "
              "BoundingBox_CropSize_GT BinaryCode_Loss_Type mask_binary_code_loss use_histgramm_weighted_binary_loss "
              "output_kernel_size resnet_layer concat_encoder_decoder predict_entire_mask efficientnet_key "
              "load_checkpoint tensorboard_path check_point_path total_iteration optimizer_type batch_size "
              "learning_rate binary_loss_weight Detection_reaults padding_ratio resize_method use_peper_salt "
              "use_motion_blur divide_number_each_itration number_of_itration detector").split()
    assert not [k for k in needed if k not in cfg]
    assert cfg["efficientnet_key"] in ("b4", "b5") and cfg["detector"] == "FCOS" and cfg["bop_challange"] == "True"
    zp = tmp_path / "ZebraPose"
    (zp / "datasets" / "BOP_DATASETS").mkdir(parents=True)
    (zp / "datasets" / "BOP_DATASETS" / "dgtiny").symlink_to(ds)
    here = zp / "zebrapose"  # their cwd and dirname(__file__)
    (here / "tools_for_BOP").mkdir(parents=True)
    det = json.loads((here / cfg["Detection_reaults"]).read_text())
    assert det == json.loads((ds / "test" / "test_bboxes" / "oracle_dgtiny_test.json").read_text())
    assert (here / cfg["bop_path"] / "dgtiny" / cfg["training_data_folder"]).is_dir()
    n_train = {}
    for sd in scenes(ds, "train_pbr"):
        gt, _, info = _gt(sd)
        for k in gt:
            for g, inf in zip(gt[k], info[k]):
                n_train[g["obj_id"]] = n_train.get(g["obj_id"], 0) + (inf["visib_fract"] > 0.2)
    assert int(cfg["batch_size"]) == min(32, *n_train.values())  # drop_last=True: a batch must fit
    info_py = here / "tools_for_BOP" / "common_dataset_info.py"
    info_py.write_text(_zp_file({1: ["lmo_obj_name_obj_id = {'ape': 1}", "lmo_symmetry_obj = {'eggbox'}"],
                                 194: _ZP_INFO_END}, 197)[:-1])  # no newline at the end, as theirs
    (here / "test.py").write_text(_zp_file(_ZP_TEST, 424))
    (here / "test_vivo.py").write_text(_zp_file(_ZP_VIVO, 240))
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(git + ["init", "-q", str(zp)], check=True)
    fixes = ds / "zebrapose" / "zebrapose_1cb0a1c_fixes.patch"
    patch = (ds / "zebrapose" / "dgtiny.patch").read_text()
    other = tmp_path / "dgother.patch"
    other.write_text(patch.replace("dgtiny", "dgother").replace("'teabox'", "'box'"))
    for p in (fixes, ds / "zebrapose" / "dgtiny.patch", other):
        subprocess.run(git + ["apply", str(p)], cwd=zp, check=True)
    subprocess.run(git + ["apply", "-R", "--check", str(fixes)], cwd=zp, check=True)  # TRAINING.md's skip test
    ns: dict = {}
    exec(info_py.read_text(), ns)
    assert ns["get_obj_info"]("dgtiny") == ({"teabox": 1, "can": 2}, ["can"])
    assert ns["get_obj_info"]("dgother")[0] == {"box": 1, "can": 2} and ns["get_obj_info"]("lmo")[0] == {"ape": 1}
    with pytest.raises(AssertionError):
        ns["get_obj_info"]("nope")
    assert (here / "config" / "config_BOP" / "dgtiny" / "exp_dgtiny_BOP.txt").read_text() == text
    t = (here / "test.py").read_text()
    assert "                if configs['use_icp']:" in t and "return np.float64(np.nan)" in t
    assert 'scene_id, "scene_camera.json")):' in (here / "test_vivo.py").read_text()
    md = (ds / "TRAINING.md").read_text()
    for must in ("git apply $EXPORT/zebrapose/dgtiny.patch", "ln -s $EXPORT datasets/BOP_DATASETS/dgtiny",
                 "--obj_name teabox", "--obj_name can", "--sym_aware_training", "train_pbr_GT_v2", "Re-exporting",
                 "datagen evaluate --dataset $EXPORT --split test"):
        assert must in md, must


def test_trainer_files_are_python_with_every_template_placeholder_filled(exports):
    """The files made from datagen/export/templates/ (see tests/test_templates.py) in real exports."""
    for trainer, ds in exports.items():
        files = [ds / "TRAINING.md", *(ds / trainer).iterdir()]
        assert len(files) >= 5, files
        left = [f"{p}: {ln}" for p in files for ln in p.read_text().splitlines() if "__DATAGEN_" in ln]
        assert left == []
        for p in (ds / trainer).glob("*.py"):
            ast.parse(p.read_text(), filename=str(p))


def test_export_renumbers_objects_contiguously(src, tmp_path):
    """Object ids 3 and 7 in the source become 1 and 2, models, textures and labels renamed with them."""
    d = tmp_path / "ids37"
    shutil.copytree(src, d, copy_function=shutil.copy2)
    remap = {1: 3, 2: 7}
    info = json.loads((d / "models" / "models_info.json").read_text())
    (d / "models" / "models_info.json").write_text(json.dumps({str(remap[int(k)]): v for k, v in info.items()}))
    for old, new in remap.items():
        ply = d / "models" / f"obj_{old:06d}.ply"
        data = ply.read_bytes()
        tex = d / "models" / f"obj_{old:06d}.png"
        if tex.is_file():
            tex.rename(d / "models" / f"obj_{new:06d}.png")
            data = data.replace(f"TextureFile obj_{old:06d}.png".encode(), f"TextureFile obj_{new:06d}.png".encode())
        (d / "models" / f"obj_{new:06d}.ply").write_bytes(data)
        ply.unlink()
    for f in d.glob("*/*/scene_gt.json"):
        gt = json.loads(f.read_text())
        f.write_text(json.dumps({k: [dict(g, obj_id=remap[g["obj_id"]]) for g in v] for k, v in gt.items()}))
        (f.parent / ".content.datagen.json").unlink()  # an edited copy is the user's (docs/validate-and-reruns.md)
    t = d / "test_targets_bop19.json"
    t.write_text(json.dumps([dict(x, obj_id=remap[x["obj_id"]]) for x in json.loads(t.read_text())]))
    (d / "models" / "names.json").unlink(missing_ok=True)
    out = tmp_path / "exp"
    man = export_dataset(d, out, "gdrnet", name="dgids", progress=False)
    assert man["id_map"] == {"3": 1, "7": 2}
    assert sorted(json.loads((out / "models" / "models_info.json").read_text())) == ["1", "2"]
    head = (out / "models" / "obj_000001.ply").read_bytes().split(b"end_header")[0]
    assert b"TextureFile obj_000001.png" in head and (out / "models" / "obj_000001.png").is_file()
    for sd in scenes(out, "train_pbr"):
        ids = {g["obj_id"] for v in json.loads((sd / "scene_gt.json").read_text()).values() for g in v}
        assert ids <= {1, 2}
    assert {x["obj_id"] for x in json.loads((out / "test_targets_bop19.json").read_text())} <= {1, 2}


def test_export_errors_and_rerun(src, exports, tmp_path):
    with pytest.raises(DatagenError, match="lowercase letters and digits"):
        export_dataset(src, tmp_path / "a", "gdrnet", name="my_set", progress=False)
    with pytest.raises(DatagenError, match="special-case"):
        export_dataset(src, tmp_path / "a", "gdrnet", name="ycbv", progress=False)
    with pytest.raises(DatagenError, match="--for must be one of"):
        export_dataset(src, tmp_path / "a", "pvnet", progress=False)
    with pytest.raises(DatagenError, match="inside the input"):
        export_dataset(src, src / "exp", "gdrnet", progress=False)
    with pytest.raises(DatagenError, match="camera.json: missing; DATASET must be a BOP dataset"):
        export_dataset(src / "train_pbr", tmp_path / "a", "gdrnet", progress=False)
    # same options: nothing redone; other options into the same folder: refused
    before = (exports["gdrnet"] / "export.json").stat().st_mtime_ns
    export_dataset(src, exports["gdrnet"], "gdrnet", name="dgtiny", progress=False)
    assert (exports["gdrnet"] / "export.json").stat().st_mtime_ns == before
    with pytest.raises(DatagenError, match="exists and is not an export"):
        export_dataset(src, exports["gdrnet"], "gdrnet", name="dgtiny", fps_count=8, progress=False)

def test_an_interrupted_export_resumes_to_the_same_result(src, exports, tmp_path, monkeypatch):
    from datagen.export import layout
    real = layout._export_scene
    calls = []

    def dies_on_the_second_scene(*a, **kw):
        calls.append(1)
        if len(calls) == 2:
            dst = a[3]  # _export_scene(src, out, sd, dst, ...)
            part = dst.parent / f".part_{dst.name}"  # a half-written scene left behind
            (part / "rgb").mkdir(parents=True)
            (part / "rgb" / "000000.jpg").write_bytes(b"half")
            raise KeyboardInterrupt
        return real(*a, **kw)
    out = tmp_path / "resume"
    monkeypatch.setattr(layout, "_export_scene", dies_on_the_second_scene)
    with pytest.raises(KeyboardInterrupt):
        export_dataset(src, out, "gdrnet", name="dgtiny", progress=False)
    done = [p for p in (tmp_path / ".tmp_resume").glob("*/0*") if p.is_dir()]
    assert not out.exists() and len(done) == 1  # one scene finished before the interruption
    monkeypatch.setattr(layout, "_export_scene", real)
    export_dataset(src, out, "gdrnet", name="dgtiny", progress=False)
    assert not (tmp_path / ".tmp_resume").exists()
    assert "OK" in datagen("validate", out).stdout
    ref = exports["gdrnet"]
    files = sorted(str(p.relative_to(ref)) for p in ref.rglob("*") if p.is_file() and p.name != "export.json")
    assert files == sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file() and p.name != "export.json")
    for f in files:  # the same bytes as an uninterrupted export (the snippets name the same dataset)
        assert (ref / f).read_bytes() == (out / f).read_bytes(), f


@pytest.mark.parametrize("style", ["gdrnet", "zebrapose"])
def test_evaluate_reads_the_trainers_result_csvs(exports, tmp_path, style):
    """GDR-Net writes unpadded ids and per-image times; ZebraPose zero-padded ids and time -1."""
    ds = exports[style if style == "zebrapose" else "gdrnet"]
    rows = ["scene_id,im_id,obj_id,score,R,t,time"]
    targets = json.loads((ds / "test_targets_bop19.json").read_text())
    keys = {(t["scene_id"], t["im_id"]) for t in targets}
    for sd, im, i, oid, K, R, t, info in _instances(ds, "test"):
        if (int(sd.name), im) not in keys or info["visib_fract"] < 0.1:
            continue
        sid = f"{int(sd.name):06d}" if style == "zebrapose" else str(int(sd.name))
        imid = f"{im:06d}" if style == "zebrapose" else str(im)
        rows.append(f"{sid},{imid},{oid},1.0,{' '.join(map(str, R.ravel()))},{' '.join(map(str, t + [2, 0, 0]))},"
                    f"{-1 if style == 'zebrapose' else 0.0312}")
    csv = tmp_path / "method_dgtiny-test.csv"
    csv.write_text("\n".join(rows) + "\n")
    res = evaluate_files(ds, "test", csv)
    assert res["overall"]["instances"] == len(rows) - 1 and res["overall"]["missing"] == 0
    assert res["overall"]["add_s"] == pytest.approx(100.0)
    assert res["overall"]["trans_err_mm"] == pytest.approx(2.0, abs=1e-6)
