import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from datagen.objects import DEFAULT_LIBRARY, UNSEEN, ObjectLibrary, models_info_entry
from datagen.ply import read_ply, write_ply
from datagen.procedural import uv_box

from conftest import datagen


def _digest(folder: Path) -> dict:
    """sha256 of a models folder's files (hidden names, i.e. the command's own record, left out)."""
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(folder.iterdir())
            if p.is_file() and not p.name.startswith(".")}


def test_datagen_objects_rebuilds_the_shipped_files_bit_identically(tmp_path):
    datagen("objects", "--out", tmp_path)
    assert _digest(tmp_path / "models") == _digest(DEFAULT_LIBRARY)


def test_objects_never_replaces_a_users_models_and_reruns_over_its_own(tmp_path):
    """A folder holding a user's obj_000001.ply and models_info.json (or a dataset's models/) is refused for
    both libraries with nothing written; the command's own earlier output, or files of the same bytes (the
    repository's objects/), are rebuilt in place; an empty --out is a message, not the current folder."""
    user = tmp_path / "user" / "models"
    user.mkdir(parents=True)
    (user / "obj_000001.ply").write_text("my scan")
    (user / "models_info.json").write_text("{}")
    for flags in ([], ["--unseen"]):
        p = datagen("objects", "--out", tmp_path / "user", *flags, check=False)
        assert p.returncode == 2 and "obj_000001.ply" in p.stderr and "did not write" in p.stderr, p.stderr
        assert sorted(q.name for q in (tmp_path / "user").rglob("*")) == ["models", "models_info.json", "obj_000001.ply"]
        assert (user / "obj_000001.ply").read_text() == "my scan"
    datagen("objects", "--out", tmp_path / "mine")
    datagen("objects", "--out", tmp_path / "mine")  # its own files: rebuilt
    same = tmp_path / "same" / "models"
    shutil.copytree(DEFAULT_LIBRARY, same)  # the same bytes, no record (a checkout's objects/)
    datagen("objects", "--out", tmp_path / "same")
    assert _digest(same) == _digest(DEFAULT_LIBRARY)
    (tmp_path / "mine" / "models" / "names.json").write_text("{}")  # changed since: the user's now
    p = datagen("objects", "--out", tmp_path / "mine", check=False)
    assert p.returncode == 2 and "names.json" in p.stderr
    p = datagen("objects", "--out", "", check=False)
    assert p.returncode == 2 and "--out '': empty" in p.stderr


def test_unseen_objects_are_a_bop_dataset_that_no_shipped_recipe_renders(tmp_path):
    """`datagen objects --unseen`: the learned remover's held-out objects, rebuilt the same every time."""
    import yaml

    from datagen.recipe import load_recipe
    datagen("objects", "--unseen", "--out", tmp_path / "a")
    datagen("objects", "--unseen", "--out", tmp_path / "b")
    assert _digest(tmp_path / "a" / "models") == _digest(tmp_path / "b" / "models")
    lib = ObjectLibrary(tmp_path / "a" / "models")
    names = json.loads((tmp_path / "a" / "models" / "names.json").read_text())
    assert list(names) == UNSEEN == ["cereal", "bottle", "book"]
    shipped = set(json.loads((DEFAULT_LIBRARY / "names.json").read_text()))
    for p in (Path(__file__).resolve().parent.parent / "blender_scenes").glob("*.yaml"):
        objs = (yaml.safe_load(p.read_text()) or {}).get("objects") or {}
        used = {t["object"] for t in objs.get("targets") or []} | set((objs.get("distractors") or {}).get("library") or [])
        assert not used & set(names) and used <= shipped | {None}, (p.name, used)
    for n in names:  # textured cartons, a vertex-coloured bottle; the models as BOP states them
        m = lib.get(n)
        assert (m.mesh.uv is not None) == (n != "bottle") and (m.mesh.colors is not None) == (n == "bottle")
        v = m.mesh.vertices
        assert m.info["size_z"] == pytest.approx(v[:, 2].max() - v[:, 2].min())
    assert lib.get("bottle").info["symmetries_continuous"][0]["axis"] == [0, 0, 1]
    r = load_recipe(Path(__file__).resolve().parent.parent / "blender_scenes" / "bop_pbr.yaml",
                    {"objects.bop_dataset": str(tmp_path / "a")})
    assert len(r.objects.targets) == 3 and r.render.camera_json == (tmp_path / "a" / "camera.json").resolve()
    cam = json.loads(r.render.camera_json.read_text())
    assert cam["fx"] != cam["fy"] and (cam["width"], cam["height"]) == (640, 480)


def test_models_info_matches_meshes_and_symmetries():
    lib = ObjectLibrary()
    names = {n: lib.get(n) for n in ("teabox", "can", "sugarbox", "puddingbox", "mug", "woodblock")}
    for m in names.values():
        v = m.mesh.vertices
        lo, hi = v.min(0), v.max(0)
        assert np.allclose((lo + hi) / 2, 0, atol=1e-6), "origin at the bounding-box centre"
        assert m.info["size_x"] == pytest.approx(hi[0] - lo[0])
        assert m.info["min_z"] == pytest.approx(lo[2])
        d = np.linalg.norm(v[:, None] - v[None], axis=-1).max()
        assert m.info["diameter"] == pytest.approx(d, rel=1e-6)
    assert names["teabox"].info["size_x"] == pytest.approx(142)
    assert not names["teabox"].symmetric and not names["mug"].symmetric
    assert names["can"].info["symmetries_continuous"][0]["axis"] == [0, 0, 1]
    assert len(names["woodblock"].info["symmetries_discrete"]) == 7  # square prism: D4 minus identity
    for s in names["woodblock"].info["symmetries_discrete"]:
        T = np.array(s).reshape(4, 4)
        assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3))


def test_fixed_marker_layouts_are_rigid_body_like():
    lib = ObjectLibrary()
    for name in ("teabox", "can", "sugarbox", "puddingbox", "mug", "woodblock"):
        m = lib.get(name)
        c = m.marker_centers
        assert 3 <= len(c) <= 5
        _, d, _ = trimesh.proximity.closest_point(m.trimesh, c)
        assert np.allclose(d, m.marker_radius, atol=1e-3), "on the surface, touching it"
        pair = [np.linalg.norm(a - b) for i, a in enumerate(c) for b in c[i + 1:]]
        assert min(pair) >= 2 * m.marker_radius + 10
        pair = sorted(pair)
        assert min(np.diff(pair)) >= 4.0, "pairwise distances distinct: the layout is asymmetric"


def test_ply_header_uses_bop_type_names_and_round_trips(tmp_path):
    mesh = uv_box((10, 20, 30))
    write_ply(tmp_path / "obj_000001.ply", mesh, "obj_000001.png")
    header = (tmp_path / "obj_000001.ply").read_bytes().split(b"end_header")[0].decode()
    assert "float32" not in header and "property float x" in header and "property float texture_u" in header
    assert "property list uchar int vertex_indices" in header
    (tmp_path / "obj_000001.png").write_bytes((DEFAULT_LIBRARY / "obj_000001.png").read_bytes())
    back = read_ply(tmp_path / "obj_000001.ply")
    assert np.allclose(back.vertices, mesh.vertices) and np.array_equal(back.faces, mesh.faces)
    assert np.allclose(back.uv, mesh.uv) and back.texture.name == "obj_000001.png"


def test_user_bop_models_folder_loads_with_texture_and_generated_markers(tmp_path):
    """A YCB-V-style folder: textured PLY, models_info.json, no names.json or markers.json."""
    mesh = uv_box((60, 40, 30))
    write_ply(tmp_path / "obj_000007.ply", mesh, "obj_000007.png")
    (tmp_path / "obj_000007.png").write_bytes((DEFAULT_LIBRARY / "obj_000004.png").read_bytes())
    (tmp_path / "models_info.json").write_text(json.dumps({"7": models_info_entry(mesh, None)}))
    lib = ObjectLibrary(tmp_path)
    m = lib.get("obj_000007")
    assert m.obj_id == 7 and lib.resolve(7) == 7
    assert m.mesh.texture == tmp_path / "obj_000007.png"
    assert len(m.marker_centers) == 4
    with pytest.raises(Exception, match="unknown object 'teabox'"):
        lib.resolve("teabox")
