"""Paired comparisons of two estimators (two training variants) on the same test instances.

Per test instance i and training seed s, a model either succeeds (ADD-(S) < 0.1 d) or not, and
contributes (T - e)/T to the AUC (T = 0.1 m, 0 beyond). Both metrics are means of these per-instance
values, so a difference between two variants is a mean of paired differences, and its uncertainty
comes from two sources: which test instances were drawn and which training seeds. The bootstrap
resamples both: instances jointly for the two variants (paired), and seeds jointly as well where the
two variants' seeds are matched (seed s of each started from the same weights and saw the same samples
in the same order: the seed's shared effect cancels in the difference), else independently per variant.
McNemar's exact test asks whether the discordant instances (one succeeds, the other fails, seed by
seed) split unevenly.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.stats import binomtest

from ..errors import DatagenError
from .metrics import AUC_MAX_M


def per_instance_errors(runs: list[tuple]) -> tuple[list[tuple], np.ndarray, np.ndarray]:
    """For results CSVs of several seeds on one split, [(dataset, split, csv), ...]: the test instances'
    keys (scene, im, obj, k), their (seeds, instances) ADD-(S) errors in mm (inf = missed) and the
    diameters, in one instance order for every CSV."""
    from .evaluate import evaluate_files
    keys, errs, diam = None, [], None
    for dataset, split, csv in runs:
        inst = evaluate_files(dataset, split, csv)["instances"]
        k = [(i["scene_id"], i["im_id"], i["obj_id"], i["k"]) for i in inst]
        order = sorted(range(len(k)), key=lambda i: k[i])
        k = [k[i] for i in order]
        if keys is None:
            keys, diam = k, np.array([inst[i]["diameter"] for i in order], float)
        elif k != keys:
            raise DatagenError(f"{csv}: evaluated on other test instances ({dataset}, {split}) than {runs[0][2]}")
        errs.append([np.inf if inst[i]["add_s"] is None else inst[i]["add_s"] for i in order])
    return keys, np.array(errs, float), diam


def instance_values(errors_mm: np.ndarray, diameters_mm: np.ndarray, metric: str) -> np.ndarray:
    """Per-instance value whose mean is the metric, in percent: 'add_s' (recall at 0.1 d) or 'auc_add_s'."""
    e = np.asarray(errors_mm, float)
    if metric == "add_s":
        return 100.0 * (e < 0.1 * np.asarray(diameters_mm, float))
    if metric == "auc_add_s":
        T = AUC_MAX_M * 1000.0
        return 100.0 * np.clip((T - e) / T, 0.0, None) * np.isfinite(e)
    raise ValueError(f"unknown metric {metric}")


@dataclass
class Comparison:
    diff: float          # mean(A) - mean(B), points
    lo: float            # 95 % bootstrap CI
    hi: float
    mcnemar_p: float | None   # exact McNemar on success (add_s only)
    a_only: int          # discordant pairs: A succeeds, B fails (over seeds)
    b_only: int
    instances: int
    seeds: tuple[int, int]


def compare(a: np.ndarray, b: np.ndarray, success_a: np.ndarray | None = None, success_b: np.ndarray | None = None,
            n_boot: int = 10000, seed: int = 0, level: float = 0.95, matched: bool = False) -> Comparison:
    """a, b: (seeds, instances) per-instance values of two variants on the same instances (columns
    aligned). success_*: the same shape, booleans for McNemar (defaults to a > 0, b > 0). matched: row s
    of a and of b share their training seed, so seeds are resampled jointly."""
    a, b = np.atleast_2d(np.asarray(a, float)), np.atleast_2d(np.asarray(b, float))
    if a.shape[1] != b.shape[1] or a.shape[1] == 0:
        raise ValueError(f"paired comparison needs the same test instances (got {a.shape[1]} and {b.shape[1]})")
    if matched and len(a) != len(b):
        raise ValueError(f"matched seeds need as many seeds for both variants (got {len(a)} and {len(b)})")
    n = a.shape[1]
    rng = np.random.default_rng(seed)
    diffs = np.empty(n_boot)
    for k in range(0, n_boot, 500):
        m = min(500, n_boot - k)
        idx = rng.integers(0, n, (m, n))
        sa = rng.integers(0, len(a), (m, len(a)))
        sb = sa if matched else rng.integers(0, len(b), (m, len(b)))
        # mean over resampled seeds of each variant, on the resampled instances
        ma = np.stack([a[sa[j]][:, idx[j]].mean() for j in range(m)])
        mb = np.stack([b[sb[j]][:, idx[j]].mean() for j in range(m)])
        diffs[k:k + m] = ma - mb
    q = (1 - level) / 2
    lo, hi = np.quantile(diffs, [q, 1 - q])
    sa = a > 0 if success_a is None else np.atleast_2d(success_a).astype(bool)
    sb = b > 0 if success_b is None else np.atleast_2d(success_b).astype(bool)
    k = min(len(sa), len(sb))  # seed s of A against seed s of B
    a_only = int((sa[:k] & ~sb[:k]).sum())
    b_only = int((~sa[:k] & sb[:k]).sum())
    p = binomtest(a_only, a_only + b_only, 0.5).pvalue if a_only + b_only else 1.0
    return Comparison(float(a.mean() - b.mean()), float(lo), float(hi), float(p), a_only, b_only, n,
                      (len(a), len(b)))


def verdict(c: Comparison, relation: str = ">", margin: float = 5.0) -> str:
    """'A > B': holds when the whole CI is above 0, reversed when below, else not separable.
    'A ~ B': holds when the CI lies within +-margin points, differs when it excludes 0."""
    if relation == ">":
        if c.lo > 0:
            return "holds"
        if c.hi < 0:
            return "reversed"
        return "not separable at this scale"
    if relation == "~":
        if -margin <= c.lo and c.hi <= margin:
            return f"holds (within ±{margin:g} points)"
        if c.lo > 0 or c.hi < 0:
            return "differs"
        return "not separable at this scale"
    raise ValueError(relation)


def combine(verdicts: list[str]) -> str:
    """A chain of '>' orderings (e.g. II < V < IV): holds if all hold, reversed if any is reversed."""
    if any(v == "reversed" for v in verdicts):
        return "reversed"
    if all(v == "holds" for v in verdicts):
        return "holds"
    return "not separable at this scale"
