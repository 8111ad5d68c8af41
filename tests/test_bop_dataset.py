"""A user's BOP dataset in, its training split out (`datagen render --bop-dataset DIR`): the models as BOP
datasets ship them (ASCII PLY with normals and RGBA vertex colours, binary PLY with UV texture and no
normals) and its own camera (fx != fy), with the labels checked against the models as rendered."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
import trimesh

from datagen.objects import ObjectLibrary, models_info_entry
from datagen.ply import MeshData

from conftest import TINY, datagen
from helpers import rasterize, read_mask, scenes

pytestmark = pytest.mark.slow
CAMERA = {"fx": 150.0, "fy": 151.5, "cx": 81.3, "cy": 58.2, "width": 160, "height": 120, "depth_scale": 0.1}


def _ascii_coloured(path, tm: trimesh.Trimesh, rgba: np.ndarray) -> None:
    """MeshLab's ASCII layout (LM, LM-O): x y z nx ny nz red green blue alpha."""
    v, n, f = tm.vertices, tm.vertex_normals, tm.faces
    head = ["ply", "format ascii 1.0", "comment VCGLIB generated", f"element vertex {len(v)}",
            *(f"property float {k}" for k in ("x", "y", "z", "nx", "ny", "nz")),
            *(f"property uchar {k}" for k in ("red", "green", "blue", "alpha")),
            f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    rows = [" ".join([*(f"{x:.6f}" for x in (*p, *q)), *(str(int(c)) for c in col)]) for p, q, col in zip(v, n, rgba)]
    path.write_text("\n".join(head + rows + [f"3 {a} {b} {c}" for a, b, c in f]) + "\n")


def _binary_textured(path, tm: trimesh.Trimesh, uv: np.ndarray, texture: str) -> None:
    """YCB-V's layout: binary, x y z texture_u texture_v, TextureFile, no normals."""
    v = np.zeros(len(tm.vertices), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("u", "<f4"), ("v", "<f4")])
    v["x"], v["y"], v["z"] = tm.vertices.T
    v["u"], v["v"] = uv.T
    f = np.zeros(len(tm.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    f["n"], f["i"] = 3, tm.faces
    head = ["ply", "format binary_little_endian 1.0", f"comment TextureFile {texture}", f"element vertex {len(v)}",
            *(f"property float {k}" for k in ("x", "y", "z", "texture_u", "texture_v")),
            f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    path.write_bytes(("\n".join(head) + "\n").encode() + v.tobytes() + f.tobytes())


@pytest.fixture(scope="module")
def bop_dataset(tmp_path_factory):
    root = tmp_path_factory.mktemp("userbop") / "mybop"
    models = root / "models"
    models.mkdir(parents=True)
    rng = np.random.default_rng(0)
    box = trimesh.creation.box((130.0, 90.0, 60.0)).subdivide().subdivide()
    _ascii_coloured(models / "obj_000001.ply", box, np.c_[rng.integers(40, 220, (len(box.vertices), 3)),
                                                         np.full(len(box.vertices), 255)])
    cyl = trimesh.creation.cylinder(radius=40.0, height=140.0, sections=32)
    ang = np.arctan2(cyl.vertices[:, 1], cyl.vertices[:, 0])
    uv = np.c_[(ang + np.pi) / (2 * np.pi), (cyl.vertices[:, 2] + 70.0) / 140.0]
    tex = np.zeros((64, 64, 3), np.uint8)
    tex[::8] = (30, 160, 230)
    tex[:, ::8] = (230, 120, 30)
    cv2.imwrite(str(models / "obj_000002.png"), tex)
    _binary_textured(models / "obj_000002.ply", cyl, uv, "obj_000002.png")
    info = {str(i): models_info_entry(MeshData(np.asarray(m.vertices), np.asarray(m.faces)), None)
            for i, m in ((1, box), (2, cyl))}
    (models / "models_info.json").write_text(json.dumps(info))
    (root / "camera.json").write_text(json.dumps(CAMERA))
    out = root.parent / "train"
    datagen("render", TINY, "--out", out, "--bop-dataset", root, "--no-progress")
    return root, out


def test_a_bop_dataset_renders_with_its_objects_and_camera(bop_dataset):
    root, out = bop_dataset
    cam = json.loads((out / "camera.json").read_text())
    assert {k: cam[k] for k in CAMERA} == CAMERA  # the dataset's own camera, fx != fy, written as given
    ids, ious = set(), []
    lib = ObjectLibrary(out / "models")
    for sd in scenes(out):
        gt = json.loads((sd / "scene_gt.json").read_text())
        cams = json.loads((sd / "scene_camera.json").read_text())
        for im, insts in gt.items():
            K = np.array(cams[im]["cam_K"]).reshape(3, 3)
            assert np.allclose(K, [[150.0, 0, 81.3], [0, 151.5, 58.2], [0, 0, 1]])
            for g, inst in enumerate(insts):
                ids.add(inst["obj_id"])
                mask = read_mask(sd / "mask" / f"{int(im):06d}_{g:06d}.png")
                if mask.sum() < 300:
                    continue
                m = lib.get(inst["obj_id"]).mesh
                proj = rasterize(K, np.array(inst["cam_R_m2c"]).reshape(3, 3), inst["cam_t_m2c"], m.vertices,
                                 m.faces, mask.shape)
                ious.append((mask & proj).sum() / (mask | proj).sum())
    assert ids == {1, 2}  # both of the dataset's objects, none of the recipe's
    assert len(ious) >= 3 and min(ious) >= 0.97, ious
    for sd in scenes(out):  # the vertex colours and the texture reach the image: the objects are not grey
        rgb = cv2.imread(str(sd / "rgb" / "000000.png"))
        mask = read_mask(sd / "mask_visib" / "000000_000000.png")
        if mask.sum() > 100:
            assert rgb[mask].std(0).max() > 8, sd


def test_bad_bop_datasets_are_named(tmp_path, bop_dataset):
    root, _ = bop_dataset
    p = datagen("render", TINY, "--out", tmp_path / "o", "--bop-dataset", tmp_path / "none", check=False)
    assert p.returncode == 2 and "objects.bop_dataset" in p.stderr and "folder not found" in p.stderr, p.stderr
    half = tmp_path / "half"
    (half / "models").mkdir(parents=True)
    p = datagen("render", TINY, "--out", tmp_path / "o", "--bop-dataset", half, check=False)
    assert p.returncode == 2 and "models_info.json: not found" in p.stderr, p.stderr
    assert not (tmp_path / "o").exists()
