"""Matching a real dataset's objects to the study's (its ids are its own), and the split spec."""
from __future__ import annotations

import json
import shutil

import pytest

from datagen.errors import DatagenError
from datagen.pose.realtest import match_objects, parse_spec


def _models(d, info, names=None):
    d.mkdir(parents=True)
    (d / "models_info.json").write_text(json.dumps(info))
    if names is not None:
        (d / "names.json").write_text(json.dumps(names))
    return d


def _obj(diam, x, y, z):
    return {"diameter": diam, "size_x": x, "size_y": y, "size_z": z}


def test_objects_match_by_geometry_by_name_and_never_by_guess(tmp_path):
    ours = _models(tmp_path / "ours", {"1": _obj(180.0, 60, 90, 140), "2": _obj(120.0, 66, 66, 100)},
                   {"teabox": 1, "can": 2})
    # the same meshes under other ids (sizes listed in another axis order, 0.5 % apart), plus a third object
    real = _models(tmp_path / "real", {"5": _obj(120.5, 100, 66, 66), "9": _obj(180.0, 140, 60, 90),
                                       "11": _obj(300.0, 100, 200, 250)})
    assert match_objects(ours, real) == {9: 1, 5: 2}
    assert match_objects(ours, real, wanted={2}) == {5: 2}
    # names win where both sides have them, whatever the sizes
    named = _models(tmp_path / "named", {"3": _obj(999.0, 1, 1, 1), "4": _obj(1.0, 1, 1, 1)}, {"can": 3, "mug": 4})
    assert match_objects(ours, named) == {3: 2}
    # two real objects of one size: ambiguous, says how to resolve it
    twins = _models(tmp_path / "twins", {"1": _obj(120.0, 66, 66, 100), "2": _obj(120.0, 66, 100, 66)})
    with pytest.raises(DatagenError, match="names.json"):
        match_objects(ours, twins)
    # nothing in common: names the file and the fix
    other = _models(tmp_path / "other", {"1": _obj(500.0, 100, 200, 300)})
    with pytest.raises(DatagenError, match=r"other/models_info.json: none of its objects .* objects.models_dir"):
        match_objects(ours, other)


def test_real_test_spec_names_a_split_folder(tmp_path):
    (tmp_path / "ycbv" / "test").mkdir(parents=True)
    (tmp_path / "ycbv" / "val").mkdir()
    assert parse_spec(str(tmp_path / "ycbv")) == (tmp_path / "ycbv", "test")
    assert parse_spec(f"{tmp_path / 'ycbv'}:val") == (tmp_path / "ycbv", "val")
    with pytest.raises(DatagenError, match="no split folder .*DIR\\[:SPLIT\\]"):
        parse_spec(f"{tmp_path / 'ycbv'}:train")


def _photo_split(src, dst, ids: dict[int, int], F: int = 2):
    """src's training images as a real test split is shipped: other object ids, jpg photos from a camera
    of F times the resolution (K scaled, pixel centres kept: a K the runs were not trained with), and only
    rgb/, scene_gt.json, scene_camera.json and scene_gt_info.json (no depth, no masks)."""
    import cv2
    c = (F - 1) / 2
    (dst / "models").mkdir(parents=True)
    info = json.loads((src / "models" / "models_info.json").read_text())
    for o, n in ids.items():
        shutil.copy(src / "models" / f"obj_{o:06d}.ply", dst / "models" / f"obj_{n:06d}.ply")
    (dst / "models" / "models_info.json").write_text(json.dumps({str(n): info[str(o)] for o, n in ids.items()}))
    n_inst = 0
    for sd in sorted(p for p in (src / "train_pbr").iterdir() if p.name.isdigit()):
        out = dst / "test" / sd.name
        (out / "rgb").mkdir(parents=True)
        for png in sorted((sd / "rgb").glob("*.png")):
            big = cv2.resize(cv2.imread(str(png)), None, fx=F, fy=F, interpolation=cv2.INTER_CUBIC)
            cv2.imwrite(str(out / "rgb" / f"{png.stem}.jpg"), big, [cv2.IMWRITE_JPEG_QUALITY, 95])
        gt = json.loads((sd / "scene_gt.json").read_text())
        gi = json.loads((sd / "scene_gt_info.json").read_text())
        cams = json.loads((sd / "scene_camera.json").read_text())
        for k in gt:
            gt[k] = [dict(g, obj_id=ids[g["obj_id"]]) for g in gt[k]]
            for i in gi[k]:
                for b in ("bbox_obj", "bbox_visib"):
                    x, y, w, h = i[b]
                    i[b] = [x * F, y * F, w * F, h * F] if w >= 0 else i[b]
            K = cams[k]["cam_K"]
            K[0], K[4], K[2], K[5] = K[0] * F, K[4] * F, K[2] * F + c, K[5] * F + c
            cams[k] = {"cam_K": K, "depth_scale": 1.0}
            n_inst += len(gt[k])
        for name, body in (("scene_gt.json", gt), ("scene_gt_info.json", gi), ("scene_camera.json", cams)):
            (out / name).write_text(json.dumps(body))
    return dst, n_inst


@pytest.mark.slow
def test_real_test_scores_runs_on_photos_with_only_labels_and_another_camera(tiny_dataset_320, tmp_path):
    """`datagen real-test`: two runs and the floor on a split of jpg photos from another camera, with no
    depth or masks, under other ids. The floor's poses come from the boxes and each image's own K: on photos
    of twice the resolution they must score as on the training images (a K taken from the training camera
    would put every object twice as far). Every figure is `datagen evaluate`'s on the CSVs it names."""
    from conftest import datagen
    from datagen.pose.evaluate import evaluate_files
    from datagen.pose.train import predict, train
    real, n_inst = _photo_split(tiny_dataset_320, tmp_path / "photos", {1: 7, 2: 3})
    runs = []
    for seed in (0, 1):
        runs.append(tmp_path / f"run{seed}")
        train(tiny_dataset_320, runs[-1], epochs=2, seed=seed, device="cpu", progress=False)
    out = tmp_path / "rt"
    p = datagen("real-test", "--real", f"{real}:test", "--run", f"a={runs[0]}", "--run", f"b={runs[1]}",
                "--out", out, "--device", "cpu")
    s = json.loads((out / "real_test.json").read_text())
    assert s["matched"] == {"3": 2, "7": 1} and s["instances"] == n_inst > 0, (s["matched"], s["instances"], n_inst)
    assert list(s["tables"]) == ["a", "b", "mean pose"] and "| a - mean pose | all |" in p.stdout
    assert {(c["a"], c["b"]) for c in s["comparisons"]} == {("a", "b"), ("a", "mean pose"), ("b", "mean pose")}
    for c in s["comparisons"]:
        for got in [c["overall"], *c["per_object"].values()]:
            for m in ("add_s", "auc_add_s", "auc_adds"):
                assert got[m]["lo"] <= got[m]["diff"] <= got[m]["hi"], (c["a"], c["b"], m, got[m])
    for label, t in s["tables"].items():
        res = evaluate_files(s["view"], "test", t["csv"][0])
        assert t["overall"]["auc_add_s"] == pytest.approx(res["overall"]["auc_add_s"])
        assert {o: v["add_s"] for o, v in t["per_object"].items()} == \
            pytest.approx({o: v["add_s"] for o, v in res["per_object"].items()}), label
    predict(runs[0], tiny_dataset_320, tmp_path / "floor_train.csv", split="train_pbr", device="cpu", baseline="mean")
    own = evaluate_files(tiny_dataset_320, "train_pbr", tmp_path / "floor_train.csv")["overall"]
    assert s["tables"]["mean pose"]["overall"]["auc_adds"] == pytest.approx(own["auc_adds"], abs=2.0), own
    # a rerun redoes nothing; a run that is not one is refused before anything is written
    mtime = (out / "results" / "a-0.csv").stat().st_mtime_ns
    datagen("real-test", "--real", f"{real}:test", "--run", f"a={runs[0]}", "--run", f"b={runs[1]}", "--out", out,
            "--device", "cpu")
    assert (out / "results" / "a-0.csv").stat().st_mtime_ns == mtime
    p = datagen("real-test", "--real", str(real), "--run", f"a={tmp_path / 'nothing'}", "--out", tmp_path / "r2",
                check=False)
    assert p.returncode == 2 and "nothing is no finished `datagen train` run" in p.stderr and not (tmp_path / "r2").exists()
