"""Matching a real dataset's objects to the study's (its ids are its own), and the split spec."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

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
    from datagen.pose.predict import predict
    from datagen.pose.train import train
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


def _csv_poses(path) -> list[tuple]:
    """A results CSV's rows without the time column (which differs between any two runs)."""
    rows = Path(path).read_text().splitlines()[1:]
    return [tuple(r.split(",")[:6]) for r in rows]


@pytest.mark.slow
def test_real_test_never_reports_one_run_under_another_name_nor_touches_what_it_did_not_write(tiny_dataset_320,
                                                                                             tmp_path, monkeypatch):
    """Labels that sanitise alike (`x/y`, `x_y`) each report their own run; the same label given another
    run is predicted again (its weights differ by content, whatever the files' times); a --out holding a
    user's files, or a run's own training dataset, is refused with nothing written; and every bad label,
    camera or image of the real split is named in the user's split, never in the view's copy."""
    from datagen.errors import DatagenError
    from datagen.pose.realcompare import parse_runs, run_real_test
    from datagen.pose.train import train
    from conftest import datagen
    real, _ = _photo_split(tiny_dataset_320, tmp_path / "photos", {1: 7, 2: 3})
    runs = []
    for seed in (0, 1):
        runs.append(tmp_path / f"run{seed}")
        train(tiny_dataset_320, runs[-1], epochs=1, seed=seed, device="cpu", progress=False)

    def rt(out, *specs):
        return run_real_test(parse_runs(list(specs)), f"{real}:test", out, "cpu", floor=False)

    def poses(summary, label):
        return _csv_poses(summary["tables"][label]["csv"][0])
    alone = [poses(rt(tmp_path / f"alone{i}", f"a={r}"), "a") for i, r in enumerate(runs)]
    assert alone[0] != alone[1]  # two seeds: two sets of poses
    both = rt(tmp_path / "both", f"x/y={runs[0]}", f"x_y={runs[1]}")
    assert poses(both, "x/y") == alone[0] and poses(both, "x_y") == alone[1]
    assert len(set(both["tables"]["x/y"]["csv"] + both["tables"]["x_y"]["csv"])) == 2
    rt(tmp_path / "again", f"a={runs[0]}")
    assert poses(rt(tmp_path / "again", f"a={runs[1]}"), "a") == alone[1]  # run1's model.pt is older than the CSV

    # a user's folder, and a run's own training dataset: refused, nothing written or removed
    user = tmp_path / "user"
    for rel, text in (("view/my_notes.txt", "notes"), ("real_test.md", "mine"), ("results/a-0.csv", "mine")):
        (user / rel).parent.mkdir(parents=True, exist_ok=True)
        (user / rel).write_text(text)
    before = {p: p.read_bytes() for p in user.rglob("*") if p.is_file()}
    p = datagen("real-test", "--real", f"{real}:test", "--run", f"a={runs[0]}", "--out", user, "--device", "cpu",
                check=False)
    assert p.returncode == 2 and "view/my_notes.txt" in p.stderr and "did not write" in p.stderr, p.stderr
    assert {q: q.read_bytes() for q in user.rglob("*") if q.is_file()} == before
    listing = sorted(tiny_dataset_320.rglob("*"))
    for out in (tiny_dataset_320, tiny_dataset_320 / "sub"):
        with pytest.raises(DatagenError, match="inside the input"):
            rt(out, f"a={runs[0]}")
    assert sorted(tiny_dataset_320.rglob("*")) == listing
    # our own folder with a user's file added: refused too; without it, it reruns
    (tmp_path / "again" / "view" / "notes.txt").write_text("x")
    with pytest.raises(DatagenError, match="view/notes.txt"):
        rt(tmp_path / "again", f"a={runs[1]}")
    (tmp_path / "again" / "view" / "notes.txt").unlink()
    rt(tmp_path / "again", f"a={runs[1]}")
    # a rerun stopped between writing a CSV and recording it leaves a folder the next run takes as its own
    import datagen.pose.predict as T
    real_predict = T.predict

    def stopped(*a, **k):
        real_predict(*a, **k)
        raise KeyboardInterrupt
    monkeypatch.setattr(T, "predict", stopped)
    with pytest.raises(KeyboardInterrupt):
        rt(tmp_path / "again", f"a={runs[0]}")
    monkeypatch.undo()
    assert poses(rt(tmp_path / "again", f"a={runs[0]}"), "a") == alone[0]
    # a results/ that links to a folder of the user's is theirs
    (tmp_path / "linked").mkdir()
    (tmp_path / "theirs").mkdir()
    (tmp_path / "linked" / "results").symlink_to(tmp_path / "theirs", target_is_directory=True)
    with pytest.raises(DatagenError, match="holds results "):
        rt(tmp_path / "linked", f"a={runs[0]}")
    assert not any((tmp_path / "theirs").iterdir())

    # every bad input of the real split: a message naming the user's file and the field, nothing written
    def first(sd, name):
        body = json.loads((sd / name).read_text())
        return body, body[min(body, key=int)]

    def edit(name, change):
        def do(sd):
            body, entry = first(sd, name)
            change(entry)
            (sd / name).write_text(json.dumps(body))
        return do
    cases = {
        "cam_K NaN": (edit("scene_camera.json", lambda c: c.update(cam_K=[float("nan")] * 9)), "scene_camera.json", "finite"),
        "cam_K zeros": (edit("scene_camera.json", lambda c: c.update(cam_K=[0] * 9)), "scene_camera.json", "pinhole"),
        "fx 0": (edit("scene_camera.json", lambda c: c["cam_K"].__setitem__(0, 0)), "scene_camera.json", "> 0"),
        "fx = fy = 1e30": (edit("scene_camera.json", lambda c: c["cam_K"].__setitem__(slice(0, 5, 4), [1e30, 1e30])),
                           "scene_camera.json", "field of view"),
        "8 numbers": (edit("scene_camera.json", lambda c: c.update(cam_K=c["cam_K"][:8])), "scene_camera.json", "8 number(s)"),
        "strings": (edit("scene_camera.json", lambda c: c.update(cam_K=["a"] * 9)), "scene_camera.json", "not a list of numbers"),
        "no cam_K": (edit("scene_camera.json", lambda c: c.pop("cam_K")), "scene_camera.json", "cam_K"),
        "bbox NaN": (edit("scene_gt_info.json", lambda i: i[0].update(bbox_visib=[float("nan")] * 4)),
                     "scene_gt_info.json", "bbox_visib"),
        "R x 1.01": (edit("scene_gt.json", lambda g: g[0].update(cam_R_m2c=[x * 1.01 for x in g[0]["cam_R_m2c"]])),
                     "scene_gt.json", "not a rotation"),
        "R NaN": (edit("scene_gt.json", lambda g: g[0].update(cam_R_m2c=[float("nan")] * 9)), "scene_gt.json", "finite"),
        "rgb missing": (lambda sd: sorted((sd / "rgb").iterdir())[0].unlink(), "rgb", "missing"),
        "rgb truncated": (lambda sd: (lambda f: f.write_bytes(f.read_bytes()[:200]))(sorted((sd / "rgb").iterdir())[0]),
                          "rgb/", "not a readable image"),
    }
    for i, (what, (change, file, needle)) in enumerate(cases.items()):
        bad = tmp_path / f"bad{i}"
        shutil.copytree(real, bad)
        sd = bad / "test" / "000000"
        change(sd)
        out = tmp_path / f"bad_out{i}"
        with pytest.raises(DatagenError) as e:
            run_real_test(parse_runs([f"a={runs[0]}"]), f"{bad}:test", out, "cpu", floor=False)
        msg = str(e.value)
        assert str(sd / file) in msg and needle in msg and "/view/" not in msg, (what, msg)
        assert not out.exists(), what
