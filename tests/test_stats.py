"""The study's statistics on hand-made results whose differences are known."""
from __future__ import annotations

import json

import numpy as np
import pytest

from datagen.pose.stats import combine, compare, instance_values, per_instance_errors, verdict


def test_a_true_difference_is_found_and_its_size_is_in_the_ci():
    rng = np.random.default_rng(1)
    n = 400
    a = (rng.random((3, n)) < 0.8) * 100.0   # three seeds at 80 % success
    b = (rng.random((3, n)) < 0.6) * 100.0   # three seeds at 60 %
    c = compare(a, b, n_boot=3000)
    assert c.lo > 0 and c.lo < 20 < c.hi and c.diff == pytest.approx(a.mean() - b.mean())
    assert verdict(c, ">") == "holds" and verdict(compare(b, a, n_boot=3000), ">") == "reversed"
    assert c.mcnemar_p < 1e-6 and c.a_only > c.b_only


def test_equal_inputs_give_a_ci_containing_zero():
    rng = np.random.default_rng(2)
    a = (rng.random((3, 200)) < 0.7) * 100.0
    c = compare(a, a.copy(), n_boot=2000)
    assert c.lo <= 0 <= c.hi and c.mcnemar_p == 1.0 and verdict(c, ">") == "not separable at this scale"
    assert verdict(c, "~").startswith("holds")
    # two variants of the same true quality: the 95 % CI contains 0 in (about) 95 % of studies
    covered = 0
    for k in range(40):
        x = (rng.random((3, 200)) < 0.7) * 100.0
        y = (rng.random((3, 200)) < 0.7) * 100.0
        c = compare(x, y, n_boot=1000, seed=k)
        covered += c.lo <= 0 <= c.hi
    assert covered >= 34, covered


def test_mcnemar_counts_discordant_pairs_exactly():
    a = np.zeros((1, 30), bool)
    b = np.zeros((1, 30), bool)
    a[0, :15] = True           # A alone succeeds on 15
    b[0, 15:18] = True         # B alone on 3
    c = compare(a * 100.0, b * 100.0, n_boot=200)
    from scipy.stats import binomtest
    assert (c.a_only, c.b_only) == (15, 3) and c.mcnemar_p == pytest.approx(binomtest(15, 18, 0.5).pvalue)
    assert combine(["holds", "holds"]) == "holds" and combine(["holds", "reversed"]) == "reversed"
    assert combine(["holds", "not separable at this scale"]) == "not separable at this scale"


def test_instance_values_average_to_the_metrics():
    e = np.array([5.0, 50.0, 200.0, np.inf])
    d = np.array([100.0, 100.0, 100.0, 100.0])
    assert instance_values(e, d, "add_s").mean() == pytest.approx(25.0)
    assert instance_values(e, d, "auc_add_s").mean() == pytest.approx(100 * (0.95 + 0.5) / 4)


def _csv(path, dataset, shift_every=None, shift_mm=50.0):
    """BOP results CSV of the ground truth, with t shifted on every `shift_every`-th instance."""
    rows, n = ["scene_id,im_id,obj_id,score,R,t,time"], 0
    for sd in sorted(p for p in (dataset / "train_pbr").iterdir() if p.name.isdigit()):
        for k, insts in sorted(json.loads((sd / "scene_gt.json").read_text()).items(), key=lambda kv: int(kv[0])):
            for g in insts:
                t = list(g["cam_t_m2c"])
                if shift_every and n % shift_every == 0:
                    t[2] += shift_mm
                n += 1
                rows.append(f"{int(sd.name)},{k},{g['obj_id']},1,{' '.join(map(str, g['cam_R_m2c']))},"
                            f"{' '.join(map(str, t))},0.1")
    path.write_text("\n".join(rows) + "\n")
    return path


def test_paired_differences_from_handmade_results_csvs(tiny_dataset, tmp_path):
    ds = tiny_dataset
    perfect = _csv(tmp_path / "a.csv", ds)
    half = _csv(tmp_path / "b.csv", ds, shift_every=2)  # every other instance 50 mm off: a failure
    keys, ea, diam = per_instance_errors([(ds, "train_pbr", perfect)])
    _, eb, _ = per_instance_errors([(ds, "train_pbr", half)])
    assert ea.shape == eb.shape == (1, len(keys)) and len(keys) >= 4
    sa, sb = ea < 0.1 * diam, eb < 0.1 * diam
    assert sa.all() and sb.sum() == len(keys) // 2
    c = compare(instance_values(ea, diam, "add_s"), instance_values(eb, diam, "add_s"), sa, sb, n_boot=2000)
    assert c.diff == pytest.approx(100.0 * (len(keys) - len(keys) // 2) / len(keys)) and c.lo > 0
    same = compare(instance_values(ea, diam, "add_s"), instance_values(ea, diam, "add_s"), n_boot=500)
    assert same.lo <= 0 <= same.hi
