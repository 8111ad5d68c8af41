"""`datagen real-split`: a real split (photos and poses, no masks) cut into frames to fine-tune on and frames
to score on, never neighbours, with masks ray-cast from the annotated objects, valid for every BOP reader."""
from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from datagen.errors import DatagenError
from datagen.pose.realsplit import assign_frames


def test_frames_go_in_blocks_in_turn_and_never_neighbour():
    ims = list(range(0, 300, 3))  # a subset of a sequence, as BOP test splits are
    got = assign_frames(ims, block=10, gap=2)
    pos = {im: i for i, im in enumerate(sorted(ims))}
    tune = sorted(pos[i] for i, p in got.items() if p == "tune")
    evl = sorted(pos[i] for i, p in got.items() if p == "eval")
    assert tune[:10] == list(range(10)) and evl[:8] == list(range(12, 20))  # block 2's first 2 frames left out
    assert min(abs(a - b) for a in tune for b in evl) == 3  # gap 2: the nearest pair is 3 frames apart
    assert len(got) == 100 - 2 * 9 and abs(len(tune) - len(evl)) <= 10
    for block, gap in ((0, 0), (5, 5), (3, -1)):
        with pytest.raises(DatagenError, match="--block must be >= 1 and --gap in 0..block-1"):
            assign_frames(ims, block, gap)


def test_real_split_writes_valid_parts_with_the_rendered_masks(tiny_dataset_320, tmp_path):
    """The tiny render's views as a real split ships them (jpg photos, other ids, no depth or masks), cut one
    frame per block: each scene's first frame to tune, its second to eval. Both parts pass `datagen
    validate`; their ray-cast visible masks hold the renderer's own visible pixels (only unannotated
    distractors hide more); images are links to the user's files; a rerun changes nothing; a folder with
    someone else's files is refused; a model fine-tunes on the tune part from a run on the renders."""
    from conftest import datagen
    from datagen.pose.realsplit import real_split
    from datagen.pose.train import train
    from test_realtest import _photo_split
    real, _ = _photo_split(tiny_dataset_320, tmp_path / "photos", {1: 1, 2: 2}, F=1)
    for tex in (tiny_dataset_320 / "models").glob("*.png"):  # the models as a BOP dataset ships them
        (real / "models" / tex.name).write_bytes(tex.read_bytes())
    out = tmp_path / "split"
    got = real_split(f"{real}:test", out, block=1, gap=0)
    assert got == {"tune": {"images": 2, "instances": 4}, "eval": {"images": 2, "instances": 4}}, got
    datagen("validate", out)
    cover = []
    for part, k in (("tune", "0"), ("eval", "1")):
        for sd in sorted((out / part).iterdir()):
            gt = json.loads((sd / "scene_gt.json").read_text())
            assert list(gt) == [k], (part, sd, list(gt))
            img = next((sd / "rgb").iterdir())
            assert img.is_symlink() and img.resolve() == (real / "test" / sd.name / "rgb" / img.name).resolve()
            for n in range(len(gt[k])):
                mine = cv2.imread(str(sd / "mask_visib" / f"{int(k):06d}_{n:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
                theirs = cv2.imread(str(tiny_dataset_320 / "train_pbr" / sd.name / "mask_visib" /
                                        f"{int(k):06d}_{n:06d}.png"), cv2.IMREAD_UNCHANGED) > 0
                if theirs.any():
                    cover.append((mine & theirs).sum() / theirs.sum())
    assert len(cover) >= 6 and min(cover) >= 0.95, cover
    stamp = {q: q.stat().st_mtime_ns for q in out.rglob("*.json")}
    assert real_split(f"{real}:test", out, block=1, gap=0) == got
    assert {q: q.stat().st_mtime_ns for q in out.rglob("*.json")} == stamp
    (tmp_path / "theirs").mkdir()
    (tmp_path / "theirs" / "notes.txt").write_text("mine")
    with pytest.raises(DatagenError, match="holds files `datagen real-split` did not write"):
        real_split(f"{real}:test", tmp_path / "theirs")
    base = train(tiny_dataset_320, tmp_path / "base", epochs=1, device="cpu", progress=False)
    tuned = train(out, tmp_path / "tuned", epochs=1, device="cpu", progress=False, split="tune",
                  init=tmp_path / "base")
    seen = [i["visib_fract"] >= 0.1 for sd in (out / "tune").iterdir()
            for v in json.loads((sd / "scene_gt_info.json").read_text()).values() for i in v]
    assert tuned["instances"] == sum(seen) >= 2 and tuned["config"]["init"] == str(tmp_path / "base")
    assert base["instances"] > tuned["instances"]
    assert np.isfinite(tuned["loss_history"]).all()
