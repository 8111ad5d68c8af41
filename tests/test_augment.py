"""Training augmentation for sim-to-real (`datagen train --augment sim2real`, datagen.pose.augment): the
background outside the object becomes a real photograph, the colour list is GDRNPP's, the labels are
never touched, and the same seed gives the same crops."""
from __future__ import annotations

import json

import numpy as np
import pytest


def _crops(ds, n=6):
    """Real training crops of the tiny render with their silhouettes, as gdr_sample makes them."""
    from datagen.pose.coords import CoordCache, load_models, warp_silhouette
    from datagen.pose.data import ImageCache, crop_affine, crop_box, crop, load_items
    items = load_items(ds, "train_pbr")[:n]
    models = load_models(ds, sorted({it.obj_id for it in items}))
    cache, images = CoordCache(models, None), ImageCache()
    out = []
    for it in items:
        img = images.get(it.image)
        c, s = crop_box(it.box)
        x = crop(img, c, s, 64).astype(np.float32) / 255
        tg = cache.get(it.obj_id, it.K, it.R, it.t, img.shape[:2])
        out.append((x, warp_silhouette(tg, crop_affine(c, s, 64), 64)))
    return out


def test_backgrounds_are_real_photographs_pasted_only_outside_the_object(tiny_dataset_320):
    """Over 200 draws about half the crops get a new background; where they do, every pixel inside the
    silhouette is the crop's own and the outside is a photograph (the shipped environment maps: textured,
    of many brightnesses, never the render's room), and the draws differ from one another."""
    from datagen.pose.augment import BG_PROB, backgrounds, replace_background
    maps = backgrounds()
    assert len(maps) >= 4 and all(m.ndim == 3 and m.shape[1] >= 512 for m in maps)
    rng = np.random.default_rng(0)
    crops = _crops(tiny_dataset_320)
    replaced, outs = 0, []
    for k in range(200):
        x, sil = crops[k % len(crops)]
        y = replace_background(x, sil, rng)
        inside, outside = sil >= 1.0, sil <= 0.0
        assert inside.sum() > 50 and outside.sum() > 200
        assert np.array_equal(y[inside], x[inside])
        if not np.array_equal(y, x):
            replaced += 1
            outs.append(y[outside])
            assert np.abs(y[outside] - x[outside]).mean() > 0.02  # the render's background is gone
    assert abs(replaced - 200 * BG_PROB) <= 30, replaced
    means = [o.mean() for o in outs]
    assert min(means) < 0.2 and max(means) > 0.4, (min(means), max(means))   # dark and bright places
    assert np.median([o.std() for o in outs]) > 0.03                        # texture, not flat fills
    assert len({round(float(m), 4) for m in means}) > 0.9 * len(means)      # windows differ


def test_sim2real_colour_spans_gdrnpp_ranges_and_is_seeded(tiny_dataset_320):
    """About a fifth of the crops keep their colours (the list runs with probability 0.8); the rest reach
    far darker, brighter, greyer and more saturated crops than the basic policy ever makes. Same seed, same
    crops; another seed, others."""
    from datagen.pose.augment import COLOUR_PROB, augment, sim2real_colour
    crops = [c for c, _ in _crops(tiny_dataset_320)]
    rng = np.random.default_rng(1)
    strong = [sim2real_colour(crops[k % len(crops)], rng) for k in range(400)]
    mild = [augment(crops[k % len(crops)], rng) for k in range(400)]
    same = np.mean([np.array_equal(y, crops[k % len(crops)]) for k, y in enumerate(strong)])
    assert abs(same - (1 - COLOUR_PROB)) <= 0.07, same
    lum = lambda ys: np.array([y.mean() for y in ys])  # noqa: E731
    sat = lambda ys: np.array([(y.max(2) - y.min(2)).mean() for y in ys])  # noqa: E731
    assert lum(strong).min() < lum(mild).min() - 0.05 and lum(strong).max() > lum(mild).max() + 0.05
    assert sat(strong).min() < 0.01 and sat(strong).max() > sat(mild).max() + 0.1
    a = [sim2real_colour(c, np.random.default_rng(5)) for c in crops]
    b = [sim2real_colour(c, np.random.default_rng(5)) for c in crops]
    c = [sim2real_colour(c, np.random.default_rng(6)) for c in crops]
    assert all(np.array_equal(p, q) for p, q in zip(a, b)) and not all(np.array_equal(p, q) for p, q in zip(a, c))


def test_sim2real_training_keeps_the_labels_and_records_its_settings(tiny_dataset_320, tmp_path):
    """gdr's training crops under sim2real have the very targets the basic policy gives for the same draw
    (geometry is never augmented); a run records --augment and --min-visib, trains only on instances at
    least that visible, and a run of the regress estimator is refused sim2real before anything is written."""
    from datagen.bop.dataset import open_dataset
    from datagen.errors import DatagenError
    from datagen.pose.coords import CoordCache, load_models
    from datagen.pose.data import ImageCache, load_items
    from datagen.pose.gdr import gdr_sample
    from datagen.pose.train import train
    ds = open_dataset(tiny_dataset_320)
    items = load_items(ds, "train_pbr")
    models = load_models(ds, sorted({it.obj_id for it in items}))
    cache, images = CoordCache(models, None), ImageCache()
    for it in items[:4]:
        got = {}
        for policy in ("basic", "sim2real"):
            x, tg, c, s, th = gdr_sample(it, images, cache, models[it.obj_id], 100.0, np.random.default_rng(3),
                                         policy=policy)
            got[policy] = (x, tg, c, s, th)
        (xb, tb, *gb), (xs, ts, *gs) = got["basic"], got["sim2real"]
        assert all(np.array_equal(p, q) for p, q in zip(tb, ts)) and np.allclose(gb[0], gs[0]) and gb[1:] == gs[1:]
        assert not np.array_equal(xb, xs)
    visib = sorted(json.loads(p.read_text())[k][n]["visib_fract"] for sd in (tiny_dataset_320 / "train_pbr").iterdir()
                   if sd.name.isdigit() for p in [sd / "scene_gt_info.json"] for k in json.loads(p.read_text())
                   for n in range(len(json.loads(p.read_text())[k])))
    thr = float(np.median(visib))
    rec = train(tiny_dataset_320, tmp_path / "run", epochs=1, device="cpu", progress=False, augment="sim2real",
                min_visib=thr)
    assert rec["config"]["augment"] == "sim2real" and rec["config"]["min_visib"] == thr
    assert rec["instances"] == sum(v >= thr for v in visib) < len(visib)
    with pytest.raises(DatagenError, match="--augment sim2real is the gdr estimator's"):
        train(tiny_dataset_320, tmp_path / "r2", epochs=1, device="cpu", progress=False, augment="sim2real",
              estimator="regress")
    assert not (tmp_path / "r2").exists()


def test_train_help_names_the_default_policy():
    """The CLI keeps its imports light, so its help text states the default itself: it must be augment's."""
    from conftest import datagen
    from datagen.pose.augment import DEFAULT_POLICY
    out = " ".join(datagen("train", "--help").stdout.split())
    assert f"default {DEFAULT_POLICY} for gdr" in out, out
