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


def _simulate(rng, n, seeds, mu, su, sv, se):
    """Per-instance values with known components: instance effects u (shared draw passed in), seed effects
    of sd sv, interaction of sd se."""
    return mu + su[None, :] + rng.normal(0, sv, (seeds, 1)) + rng.normal(0, se, (seeds, n))


def test_power_components_and_needed_scale_match_the_analytic_values():
    """Known components (paired instance sd 30, seed sds 3 and 2, interaction sd 20, effect 2 points):
    estimated from 600 seeds x 1000 instances they are within 20 % of the truth (the variance estimates'
    relative sd there is about sqrt(2/599) = 6 %, so 20 % is over 3 sd), and the scale they ask for
    matches the analytic formula's within 20 %."""
    from datagen.pose.power import Z95, components, decision_variance, power
    rng = np.random.default_rng(5)
    n, S = 1000, 600
    u = rng.normal(0, 30, n)
    a = _simulate(rng, n, S, 52.0, u, 3.0, 20.0)
    b = _simulate(rng, n, S, 50.0, np.zeros(n), 2.0, 20.0)
    c, source = components(a, b)
    assert source == "estimated"
    truth = dict(su2=900.0, svA=9.0, seA=400.0, svB=4.0, seB=400.0)
    for k, v in truth.items():
        assert abs(getattr(c, k) / v - 1) < 0.2, (k, getattr(c, k), v)
    # analytic: at 3 seeds, Var = (900 + 400/3 + 400/3) / n + 9/3 + 4/3 must fall below (2 / 1.96)^2
    target = (2.0 / Z95) ** 2
    want_n = (900 + 800 / 3) / (target - 13 / 3) if target > 13 / 3 else None
    assert want_n is None and c.need_instances(target, 3, 3) is None  # 3 seeds cannot decide 2 points
    want_s = (400 / 10000 * 2 + 13) / (target - 900 / 10000)  # at 10,000 instances
    assert abs(c.need_seeds(target, 10000) / want_s - 1) < 0.2, (c.need_seeds(target, 10000), want_s)
    # at 20 seeds, instances do decide it
    want_n = (900 + 800 / 20) / (target - 13 / 20)
    assert abs(c.need_instances(target, 20, 20) / want_n - 1) < 0.2, (c.need_instances(target, 20, 20), want_n)
    assert decision_variance(2.0, "~", 5.0) == pytest.approx((3.0 / Z95) ** 2)
    p = power(a, b)
    assert p.diff == pytest.approx(a.mean() - b.mean())
    assert abs(p.var_instances / ((900 + 800 / 600) / 1000) - 1) < 0.2 and abs(p.var_seeds / (13 / 600) - 1) < 0.2, p


def test_power_variance_is_the_spread_of_repeated_studies():
    """The formula's Var(diff) at 3 seeds x 200 instances matches the spread of the difference over 400
    simulated studies of that size (within 25 %: the spread's own relative sd over 400 studies is 7 %)."""
    from datagen.pose.power import components
    rng = np.random.default_rng(8)
    n, S = 200, 3
    diffs = []
    for _ in range(400):
        u = rng.normal(0, 30, n)
        diffs.append(_simulate(rng, n, S, 52.0, u, 3.0, 20.0).mean() - _simulate(rng, n, S, 50.0, 0 * u, 2.0, 20.0).mean())
    from datagen.pose.power import Components
    vi, vs = Components(900.0, 9.0, 400.0, 4.0, 400.0).parts(n, S, S)
    assert abs(np.var(diffs) / (vi + vs) - 1) < 0.25, (np.var(diffs), vi + vs)
    # and the estimate from one such study is unbiased on average over studies
    est = []
    for _ in range(200):
        u = rng.normal(0, 30, n)
        c, _ = components(_simulate(rng, n, S, 52.0, u, 3.0, 20.0), _simulate(rng, n, S, 50.0, 0 * u, 2.0, 20.0))
        est.append(sum(c.parts(n, S, S)))
    assert abs(np.mean(est) / (vi + vs) - 1) < 0.15, (np.mean(est), vi + vs)


def test_power_of_an_equivalence_and_of_no_difference():
    from datagen.pose.power import power
    rng = np.random.default_rng(3)
    u = rng.normal(0, 30, 500)
    a = _simulate(rng, 500, 3, 50.0, u, 1.0, 10.0)
    p = power(a, a.copy())
    assert p.diff == 0 and p.need_instances is None and p.need_seeds is None  # nothing decides 0 > 0
    q = power(a, a + 1.0, relation="~", margin=5.0)  # 1 point apart, margin 5: decided at some scale
    assert q.need_instances is not None and q.need_seeds is not None
    one = power(a[:1], a[:1] + 1.0, seed_var=((4.0, 100.0), (4.0, 100.0)))
    assert one.seed_part == "borrowed" and one.var_seeds == pytest.approx(8.0)
    assert power(a[:1], a[:1] + 1.0).seed_part == "unknown"


def test_cheapest_deciding_scale_is_the_analytic_optimum():
    """Known components (those above: Var = (900 + 800 / S) / n + 13 / S at S seeds and n instances) and a
    2-point effect: the cheapest (n, S) under a cost of 2 s per instance and 1 h per seed is the one a
    scan of the closed form gives, and it decides (its Var is at most the target); under 13 seeds
    nothing decides, and cheaper seeds buy more seeds and fewer instances."""
    import math

    from datagen.pose.power import Z95, Components, cheapest_scale, decision_variance
    c = Components(900.0, 9.0, 400.0, 4.0, 400.0)
    target = decision_variance(2.0)
    assert target == pytest.approx((2.0 / Z95) ** 2)
    got = cheapest_scale(c, target, instance_s=2.0, seed_s=3600.0)
    best = None
    for S in range(2, 101):  # a deciding study has 2 seeds or more (one cannot measure its seed part)
        if target > 13 / S:
            n = max(2, math.ceil((900 + 800 / S) / (target - 13 / S)))
            cost = 2.0 * n + 3600.0 * S
            best = min(best or (cost, n, S), (cost, n, S))
    assert (got.seconds, got.instances, got.seeds) == pytest.approx(best), (got, best)
    assert sum(c.parts(got.instances, got.seeds, got.seeds)) <= target
    # 13 / S < 1.04 needs 13 seeds, where ~120,000 instances would be needed: the optimum has more seeds
    assert got.seeds == 15 and got.instances == 5460, got
    cheap_seeds = cheapest_scale(c, target, instance_s=2.0, seed_s=60.0)
    assert cheap_seeds.seeds > got.seeds and cheap_seeds.instances < got.instances, (cheap_seeds, got)
    assert cheapest_scale(c, 0.0, 2.0, 3600.0) is None  # nothing decides a zero difference
    assert cheapest_scale(c, target, 2.0, 3600.0, max_seeds=12) is None  # 12 seeds cannot


def _simulate_shared(rng, n, seeds, mu, su, shared, sw, se):
    """As _simulate, with the seed effect split into a part every variant of that seed shares (the same
    initial weights and sample order: `shared`, one value per seed, passed in) and its own of sd sw."""
    return mu + su[None, :] + shared[:, None] + rng.normal(0, sw, (seeds, 1)) + rng.normal(0, se, (seeds, n))


def test_matched_seeds_cancel_the_shared_seed_effect():
    """A seed effect of sd 5 that both variants share, own seed effects of sd 1 and 1.5, interactions of
    sd 20, paired instance sd 30: matched components estimate the difference's own seed variance 1 + 2.25
    and interaction 800 (within 20 % from 600 seeds), independent ones count the shared 25 twice; the
    matched formula is the spread of repeated studies (within 25 % over 400 studies, whose own relative
    sd is 7 %), the matched CI is under half as wide and still covers the truth about 95 % of the time."""
    from datagen.pose.power import components
    rng = np.random.default_rng(11)
    n, S = 1000, 600
    u = rng.normal(0, 30, n)
    v = rng.normal(0, 5, S)
    a = _simulate_shared(rng, n, S, 52.0, u, v, 1.0, 20.0)
    b = _simulate_shared(rng, n, S, 50.0, np.zeros(n), v, 1.5, 20.0)
    m, source = components(a, b, matched=True)
    assert source == "estimated" and m.matched and m.svB == m.seB == 0
    for k, want in dict(su2=900.0, svA=3.25, seA=800.0).items():
        assert abs(getattr(m, k) / want - 1) < 0.2, (k, getattr(m, k), want)
    ind, _ = components(a, b)
    assert abs(ind.svA / 26.0 - 1) < 0.2 and abs(ind.svB / 27.25 - 1) < 0.2, ind
    with pytest.raises(ValueError, match="same seeds"):
        components(a[:3], b[:2], matched=True)
    # repeated studies of 3 seeds x 200 instances: the matched formula is their spread
    from datagen.pose.power import Components
    vi, vs = Components(900.0, 3.25, 800.0, 0.0, 0.0, True).parts(200, 3, 3)
    diffs = []
    for _ in range(400):
        u, v = rng.normal(0, 30, 200), rng.normal(0, 5, 3)
        diffs.append(_simulate_shared(rng, 200, 3, 52.0, u, v, 1.0, 20.0).mean()
                     - _simulate_shared(rng, 200, 3, 50.0, 0 * u, v, 1.5, 20.0).mean())
    assert abs(np.var(diffs) / (vi + vs) - 1) < 0.25, (np.var(diffs), vi + vs)
    # one study of 3 seeds x 1000 instances: the matched CI is the narrower (2.2x here) and holds the truth
    u, v = rng.normal(0, 30, 1000), rng.normal(0, 5, 3)
    a, b = (_simulate_shared(rng, 1000, 3, mu, uu, v, sw, 20.0) for mu, uu, sw in ((52.0, u, 1.0), (50.0, 0 * u, 1.5)))
    cm, ci = compare(a, b, n_boot=2000, matched=True), compare(a, b, n_boot=2000)
    assert cm.diff == ci.diff and 1.5 * (cm.hi - cm.lo) < ci.hi - ci.lo and cm.lo < 2.0 < cm.hi, (cm, ci)
    with pytest.raises(ValueError, match="as many seeds"):
        compare(a, b[:2], matched=True)
    covered, widths = 0, []
    for k in range(40):  # no true difference, the same shared seed effect: the CI holds 0 about 95 % of the time
        u, v = rng.normal(0, 30, 300), rng.normal(0, 5, 3)
        x = _simulate_shared(rng, 300, 3, 50.0, u, v, 1.0, 20.0)
        y = _simulate_shared(rng, 300, 3, 50.0, 0 * u, v, 1.5, 20.0)
        c, c_ind = compare(x, y, n_boot=1000, seed=k, matched=True), compare(x, y, n_boot=1000, seed=k)
        covered += c.lo <= 0 <= c.hi
        widths.append((c.hi - c.lo, c_ind.hi - c_ind.lo))
    # expected about 37 of 40 (the 3-seed bootstrap is a little short), widths in a ratio near 0.55 (here: 39, 0.64)
    w = np.mean(widths, axis=0)
    assert covered >= 34 and w[0] < 0.75 * w[1], (covered, w)


def test_the_study_matches_seeds_only_where_both_variants_have_the_same(tiny_dataset, tmp_path):
    """compare_orderings on hand-made results CSVs: I and II with seeds 0 and 1 are compared seed by seed;
    IV with seeds 1 and 2 and V with one seed are not, and V's cheapest scale is planned with matched
    seeds and the seed part of the matched orderings."""
    from datagen.study import compare_orderings
    ds, rows = tiny_dataset, {}

    def add(name, seed, every):
        csv = _csv(tmp_path / f"{name}_{seed}.csv", ds, shift_every=every)
        rows.setdefault(name, []).append({"csv": str(csv), "dataset": str(ds), "split": "train_pbr", "seed": seed})
    for name, seed, every in [("I", 1, 5), ("I", 0, 3), ("II", 0, 2), ("II", 1, 4), ("IV", 1, 3), ("IV", 2, 6),
                              ("V", 0, 2)]:
        add(name, seed, every)
    out = {(c["a"], c["b"]): c for c in compare_orderings(rows, [])}
    i_ii = out[("I", "II")]
    assert i_ii["seeds_matched"] and i_ii["add_s"]["power"]["matched"] and i_ii["add_s"]["power"]["components"]["matched"]
    assert not out[("IV", "II")]["seeds_matched"] and not out[("V", "II")]["seeds_matched"]
    # seed s of I against seed s of II, whatever the order the rows came in
    keys, e, d = per_instance_errors([(ds, "train_pbr", r["csv"]) for r in sorted(rows["I"], key=lambda r: r["seed"])])
    _, f, _ = per_instance_errors([(ds, "train_pbr", r["csv"]) for r in rows["II"]])
    from datagen.pose.power import components
    want, _ = components(instance_values(e, d, "add_s"), instance_values(f, d, "add_s"), matched=True)
    assert i_ii["add_s"]["power"]["components"] == pytest.approx(dict(want.__dict__))
    plan = out[("V", "II")]["add_s"]["power"]["plan"]
    assert plan["matched"] and plan["svA"] == pytest.approx(want.svA) and plan["seA"] == pytest.approx(want.seA)
    assert "plan" not in out[("IV", "II")]["add_s"]["power"]  # several seeds each, just not the same ones
