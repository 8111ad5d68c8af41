"""Reading a study's results: the paper's orderings compared with paired CIs, the cost of each step and
the cheapest scale that decides each ordering."""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from ..errors import DatagenError
from ..pose.power import Components, cheapest_scale, power, seed_components
from ..pose.stats import combine, compare, instance_values, per_instance_errors, verdict
from ..variants import VARIANTS


def per_instance(rows: list[dict]):
    """Per-instance errors of a variant's runs; the orderings and the curves both read them."""
    return _errors(tuple((r["dataset"], r["split"], r["csv"], Path(r["csv"]).stat().st_mtime_ns) for r in rows))


@functools.lru_cache(maxsize=64)
def _errors(runs: tuple):
    return per_instance_errors([r[:3] for r in runs])


# The paper's orderings: (A, relation, B, what), compared on the same markerless (or marker) test instances


ORDERINGS = [("I", ">", "II", "Table 2: markerless training beats fixed markers"),
             ("III", ">", "II", "Table 2: inpainting recovers from the markers"),
             ("IV", ">", "II", "Table 2: random markers beat fixed ones"),
             ("V", ">", "II", "Table 2: V lies between II and IV (above II)"),
             ("IV", ">", "V", "Table 2: V lies between II and IV (below IV)"),
             ("III", "~", "I", "Table 2: inpainting is as good as no markers"),
             ("VII", ">", "VI", "Table 3: on marker test images, the marker-trained model wins")]


def compare_orderings(results: dict, grid, removers=()) -> list[dict]:
    """Paired differences (A - B) with 95 % bootstrap CIs, McNemar and a verdict, for each ordering."""
    todo = list(ORDERINGS)
    for b in removers:
        todo += [(f"III-{b}", ">", "III", f"removal: III inpainted by {b} beats III by the default backend"),
                 (f"III-{b}", "~", "I", f"removal: III inpainted by {b} is as good as no markers")]
    for r, t, name in grid:
        if (r, t) != (0.0, 0.0) and (r >= 2.5 or t >= 4.0):
            todo.append(("I", ">", name, f"Figures 5/6: label noise sigma_R {r:g} deg, sigma_t {t:g} mm falls below "
                                         f"sigma 0"))
    fallback = {m: _seed_variance(results, m) for m in ("add_s", "auc_add_s")}
    out = []
    for a, rel, b, what in todo:
        if a not in results or b not in results:
            continue
        matched = _matched(results[a], results[b])
        ra, rb = (sorted(results[x], key=lambda r: r["seed"]) for x in (a, b))
        (ka, ea, da), (kb, eb, _) = per_instance(ra), per_instance(rb)
        if ka != kb:
            raise DatagenError(f"{a} and {b} were tested on different instances; rerun the study")
        row = {"a": a, "relation": rel, "b": b, "what": what, "instances": len(ka), "seeds": [len(ea), len(eb)],
               "seeds_matched": matched}
        for metric in ("add_s", "auc_add_s"):
            va, vb = instance_values(ea, da, metric), instance_values(eb, da, metric)
            c = compare(va, vb, success_a=ea < 0.1 * da, success_b=eb < 0.1 * da, matched=matched)
            v = verdict(c, rel)
            if metric == "add_s" and not (ea < 0.1 * da).any() and not (eb < 0.1 * da).any():  # 0 = 0 says nothing
                v = "not separable at this scale"
            row[metric] = {"diff": c.diff, "lo": c.lo, "hi": c.hi, "verdict": v,
                           "power": power(va, vb, rel, seed_var=(fallback[metric],) * 2, matched=matched).as_dict()}
            if metric == "add_s":
                row["mcnemar_p"], row["discordant"] = c.mcnemar_p, [c.a_only, c.b_only]
                row["verdict"] = v
        out.append(row)
    _plan_matched(out)
    chain = [r for r in out if r["what"].startswith("Table 2: V lies between")]
    if len(chain) == 2:
        for metric in ("add_s", "auc_add_s"):
            v = combine([r[metric]["verdict"] for r in chain])
            for r in chain:
                r[metric]["chain_verdict"] = v
                if metric == "add_s":
                    r["chain_verdict"] = v
    return out


def _matched(rows_a: list[dict], rows_b: list[dict]) -> bool:
    """Seed s of every dataset of the study starts from the same weights (torch.manual_seed(s)) and sees
    the same training samples in the same order with the same augmentation draws (the epoch's stream
    from (s, epoch); the datasets share their instances): two variants with the same 2 or more seeds are
    compared seed by seed, so the part of a seed's effect the variants share cancels."""
    sa, sb = [r["seed"] for r in rows_a], [r["seed"] for r in rows_b]
    return len(sa) >= 2 and len(set(sa)) == len(sa) and sorted(sa) == sorted(sb)


def _plan_matched(rows: list[dict]) -> None:
    """What a study of more seeds would see for an ordering with a one-seed variant: its seeds matched
    too, with the seed part of the difference (per metric) the mean of the matched orderings'. It costs
    the cheapest deciding scale (`plan` beside the power's own components)."""
    for m in ("add_s", "auc_add_s"):
        got = [r[m]["power"]["components"] for r in rows if r["seeds_matched"]]
        if not got:
            continue
        sv, se = float(np.mean([c["svA"] for c in got])), float(np.mean([c["seA"] for c in got]))
        for r in rows:
            p = r[m]["power"]
            if not r["seeds_matched"] and p.get("components") and min(r["seeds"]) == 1:
                p["plan"] = dict(Components(p["components"]["su2"], sv, se, 0.0, 0.0, True).__dict__)


def train_wall(times: dict, train_s: dict | None, jobs: int) -> float:
    """Wall time of the study's training: its step time, or, where runs were killed and resumed (a
    killed process records no step time), their own training times (kept across resumptions) over the
    models trained at once, whichever is larger."""
    own = sum(x for v in (train_s or {}).values() for x in v if x) / max(1, jobs)
    return max(times.get("train", 0.0), own)


def cost_model(times: dict, comparisons: list[dict], order: list, n_seeds: dict, train_s: dict | None = None,
                jobs: int = 1) -> dict | None:
    """Seconds per markerless test instance (the test render, with its marker twins, and every model's
    prediction and scoring), per seed (training one model of each variant that takes the study's
    seeds) and for the rest (the training render, variants, one-seed models), from this study's own
    step times: what a study of another scale would take on this machine."""
    trained = train_wall(times, train_s, jobs)
    if not comparisons or not order or not trained:
        return None
    times = dict(times, train=trained)
    n = comparisons[0]["instances"]
    multi = [v for v, s in n_seeds.items() if s > 1] or list(n_seeds)
    seeds = max(n_seeds[v] for v in multi)
    per_model = trained / len(order)
    instance_s = sum(times.get(k, 0.0) for k in ("render test", "predict", "evaluate")) / max(1, n)
    seed_s = per_model * len(multi)
    return {"instance_s": instance_s, "seed_s": seed_s, "model_s": per_model, "models_per_seed": len(multi),
            "train_s": trained, "jobs": jobs,
            "fixed_s": max(0.0, sum(times.values()) - n * instance_s - seeds * seed_s)}


def add_cheapest_scales(comparisons: list[dict], cost: dict | None) -> None:
    """Each ordering's cheapest deciding scale (`datagen.pose.power.cheapest_scale`) under `cost`; none
    without a cost model (the report then shows '-')."""
    if not cost:
        return
    for c in comparisons:
        for m in ("add_s", "auc_add_s"):
            p = c[m].get("power") or {}
            found = None
            if p.get("components") and p.get("target", 0) > 0:
                found = cheapest_scale(Components(**(p.get("plan") or p["components"])), p["target"],
                                       cost["instance_s"], cost["seed_s"], fixed_s=cost["fixed_s"])
            c[m]["cheapest"] = found.as_dict() if found else None


def _seed_variance(results: dict, metric: str) -> tuple[float, float] | None:
    """Mean seed components (sv2, se2) of the variants trained with several seeds: what a one-seed
    variant (V, the thinned noise grid) is assumed to have in the power figures."""
    comps = [seed_components(instance_values(e, d, metric)) for v in VARIANTS if len(results.get(v, ())) > 1
             for _, e, d in [per_instance(results[v])]]
    return tuple(float(np.mean(x)) for x in zip(*comps)) if comps else None
