"""How objects rest: upright drops (`physics.target_rest`), and the up direction read from renders and from
a real split's labels (datagen.rest), as `datagen real-test` reports its cover."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

from conftest import TINY, datagen
from datagen.rest import WITHIN_DEG, coverage, real_ups, rendered_ups, table_up


HEIGHT = {1: 20.0, 2: 200.0, 5: 90.0}  # mm, the synthetic objects' heights (their origins at their centres)


def _write_split(root, images):
    """A BOP split of one scene from [(R_m2c list, t list, obj_id)] per image (labels only)."""
    sd = root / "000000"
    sd.mkdir(parents=True)
    gt = {str(k): [{"obj_id": o, "cam_R_m2c": np.asarray(R).ravel().tolist(), "cam_t_m2c": list(t)} for R, t, o in im]
          for k, im in enumerate(images)}
    (sd / "scene_gt.json").write_text(json.dumps(gt))
    return root


def test_the_table_up_of_a_real_split_is_found_in_each_objects_frame(tmp_path):
    """Objects standing on a tilted table (each with its model's +z along the table normal, turned about it at
    random), seen by a camera 600 mm away: the plane through their centres gives the normal, +z in every
    object's frame within a degree; a training set resting the same way covers it, one lying on its side not.
    Two objects, or three on a line, give no plane and are left out."""
    rng = np.random.default_rng(3)
    images = []
    for _ in range(6):
        tilt = Rotation.from_euler("xy", rng.uniform(-40, 40, 2), degrees=True).as_matrix()
        # world: table z = 0, up +z; camera 600 mm above, looking down through the tilt
        Rwc = tilt @ np.diag([1.0, -1.0, -1.0])
        twc = np.array([0.0, 0.0, 600.0])
        im = []
        for o, xy in ((1, (-120.0, -80.0)), (2, (130.0, -60.0)), (5, (0.0, 120.0))):  # a triangle, jittered
            Rwo = Rotation.from_euler("z", rng.uniform(0, 360), degrees=True).as_matrix()
            two = np.array([*(np.array(xy) + rng.uniform(-30, 30, 2)), HEIGHT[o] / 2])  # resting on its base
            im.append((Rwc @ Rwo, Rwc @ (two - twc), o))
        images.append(im)
    images.append(images[0][:2])  # two objects: no plane
    line = [(np.eye(3), [x, 0.0, 600.0], 1) for x in (-100.0, 0.0, 100.0)]
    assert table_up(np.array([t for _, t, _ in line])) is None
    split = _write_split(tmp_path / "real", images)
    boxes = {o: np.array([[x, y, z] for x in (-30, 30) for y in (-30, 30) for z in (-h / 2, h / 2)], float)
             for o, h in HEIGHT.items()}
    ups = real_ups(split, boxes)
    assert sorted(ups) == [1, 2, 5] and all(len(v) == 6 for v in ups.values())
    for v in ups.values():
        assert np.degrees(np.arccos(np.clip(v @ [0, 0, 1], -1, 1))).max() < 1.0
    # without the models the plane runs through the centres, tilted by their heights (20 to 200 mm)
    centres = real_ups(split)
    assert max(np.degrees(np.arccos(np.clip(v @ [0, 0, 1], -1, 1))).max() for v in centres.values()) > 5.0
    standing = {o: np.tile([0.0, 0.0, 1.0], (10, 1)) for o in (1, 2)}
    lying = {o: np.tile([1.0, 0.0, 0.0], (10, 1)) for o in (1, 2)}
    cov, off = coverage(standing, ups), coverage(lying, ups)
    assert [cov[o]["train_share_within_deg"] for o in ("1", "2")] == [100.0, 100.0]
    assert [off[o]["train_share_within_deg"] for o in ("1", "2")] == [0.0, 0.0]
    assert cov["5"]["train_share_within_deg"] is None and cov["5"]["real_spread_deg"] < 1.0  # not trained on


@pytest.mark.slow
def test_upright_targets_rest_upright_and_free_ones_do_not(tmp_path):
    """`physics.target_rest: upright`: every target stands on its model's base (+z up within WITHIN_DEG,
    read back from the labels and the render's cam_R_w2c), turned about the vertical (their yaws differ);
    the same recipe with free drops lays the can on its side. Distractors drop free in both. `datagen
    real-test` reads the table's up from the labels alone and says how each training set covers it."""
    def render(rest):
        data = yaml.safe_load(TINY.read_text())
        data.update(scenes=6)
        data["objects"]["targets"].append({"object": "sugarbox", "count": 1})  # three a view: a table plane
        data["cameras"]["views_per_scene"] = 1
        data["physics"] = {**data.get("physics", {}), "target_rest": rest}
        recipe = tmp_path / f"{rest}.yaml"
        recipe.write_text(yaml.safe_dump(data))
        out = tmp_path / rest
        datagen("render", recipe, "--out", out, "--no-progress")
        return rendered_ups(out, "train_pbr")
    up, free = render("upright"), render("free")
    z = np.array([0.0, 0.0, 1.0])
    for o, v in up.items():
        ang = np.degrees(np.arccos(np.clip(v @ z, -1, 1)))
        assert len(v) == 6 and (ang <= WITHIN_DEG).all(), (o, ang.round(1))
    gt = json.loads((tmp_path / "upright" / "train_pbr" / "000000" / "scene_gt.json").read_text())
    assert gt["0"][0]["cam_R_m2c"] != json.loads(
        (tmp_path / "upright" / "train_pbr" / "000001" / "scene_gt.json").read_text())["0"][0]["cam_R_m2c"]
    can_free = np.degrees(np.arccos(np.clip(free[2] @ z, -1, 1)))
    assert (can_free <= WITHIN_DEG).mean() < 0.5, can_free.round(1)

    # real-test's cover table: the upright render's own labels stand for photos of upright objects (three
    # per image: a plane); a run trained on the upright render covers them, one trained on free drops less
    import shutil
    from datagen.pose.realcompare import parse_runs, run_real_test
    from datagen.pose.train import train
    real = tmp_path / "photos"
    shutil.copytree(tmp_path / "upright" / "models", real / "models")
    shutil.copytree(tmp_path / "upright" / "train_pbr", real / "test")
    for rest in ("upright", "free"):
        train(tmp_path / rest, tmp_path / f"run_{rest}", epochs=1, device="cpu", progress=False)
    s = run_real_test(parse_runs([f"upright={tmp_path / 'run_upright'}", f"free={tmp_path / 'run_free'}"]),
                      f"{real}:test", tmp_path / "rt", "cpu", floor=False)
    cov = s["rest_coverage"]
    for o in ("1", "2", "3"):
        assert cov["upright"][o]["train_share_within_deg"] == 100.0, (o, cov["upright"][o])
        assert np.degrees(np.arccos(np.clip(np.array(cov["upright"][o]["real_up"]) @ z, -1, 1))) < 5.0, cov["upright"][o]
    assert cov["free"]["2"]["train_share_within_deg"] < 50.0, cov["free"]["2"]
    assert "How the objects rest" in (tmp_path / "rt" / "real_test.md").read_text()

    # real-test's rest_prior.json drives `target_rest: prior`: the tea box given a side (+y up) rests on it
    prior = json.loads((tmp_path / "rt" / "rest_prior.json").read_text())
    assert sorted(prior["objects"]) == ["1", "2", "3"]
    prior["objects"]["1"].update(up=[0.0, 1.0, 0.0], spread_deg=3.0)
    (tmp_path / "side.json").write_text(json.dumps(prior))
    data = yaml.safe_load(TINY.read_text())
    data.update(scenes=3)
    data["cameras"]["views_per_scene"] = 1
    data["objects"]["targets"].append({"object": "sugarbox", "count": 1})
    data["physics"] = {**data.get("physics", {}), "target_rest": "prior", "rest_prior": "side.json"}
    (tmp_path / "prior.yaml").write_text(yaml.safe_dump(data))  # the prior's path relative to the recipe
    datagen("render", tmp_path / "prior.yaml", "--out", tmp_path / "prior", "--no-progress")
    side = rendered_ups(tmp_path / "prior", "train_pbr")
    assert (np.degrees(np.arccos(np.clip(side[1] @ [0.0, 1.0, 0.0], -1, 1))) <= WITHIN_DEG).all(), side[1]
    assert (np.degrees(np.arccos(np.clip(side[2] @ z, -1, 1))) <= WITHIN_DEG).all(), side[2]
    del prior["objects"]["3"]
    (tmp_path / "side.json").write_text(json.dumps(prior))
    p = datagen("render", tmp_path / "prior.yaml", "--out", tmp_path / "prior2", "--no-progress", check=False)
    assert p.returncode == 2 and "has no rest for the targets [3]" in p.stderr and not (tmp_path / "prior2").exists()


def test_a_rest_prior_draws_ups_about_its_own_with_its_spread(tmp_path):
    """`prior_rotation`: world +z lands, in the object's frame, about the prior's up with a median angle of its
    spread (4000 draws: within 10 %, about 9 standard errors), turned at random about the vertical; `read_rest_prior` refuses a file
    that is no prior, naming it."""
    from scipy.spatial.transform import Rotation as Rot

    from datagen.errors import DatagenError
    from datagen.rest import prior_rotation, read_rest_prior
    rng = np.random.default_rng(0)
    up = np.array([0.3, -0.2, 0.93])
    up /= np.linalg.norm(up)
    Rs = [prior_rotation(rng, up, 8.0) for _ in range(4000)]
    got = np.array([R.T @ [0.0, 0.0, 1.0] for R in Rs])  # world up in the object's frame
    ang = np.degrees(np.arccos(np.clip(got @ up, -1, 1)))
    assert np.median(ang) == pytest.approx(8.0, rel=0.10)
    yaw = Rot.from_matrix(np.array(Rs)).as_euler("zyx", degrees=True)[:, 0]
    assert np.histogram(yaw, bins=4, range=(-180, 180))[0].min() > 800  # every heading
    assert np.allclose([prior_rotation(rng, up, 0.0).T @ [0, 0, 1] for _ in range(3)], up)
    good = tmp_path / "p.json"
    good.write_text(json.dumps({"objects": {"2": {"up": [0, 0, 2], "spread_deg": 3.0}}}))
    assert read_rest_prior(str(good))[2][1] == 3.0 and np.allclose(read_rest_prior(str(good))[2][0], [0, 0, 1])
    for bad in ({"objects": {"2": {"up": [0, 0], "spread_deg": 3}}}, {"objects": {"2": {"up": [0, 0, 1]}}}, [1]):
        f = tmp_path / f"bad{len(str(bad))}.json"
        f.write_text(json.dumps(bad))
        with pytest.raises(DatagenError, match="not a rest prior"):
            read_rest_prior(str(f))
