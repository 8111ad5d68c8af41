"""The report of a study: STUDY/report.md's tables and its figures, from the summary alone."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..fileio import write_bytes_atomic
from ..pose.power import MIN_SEEDS, SCALE_SEARCH_SEEDS
from ..variants import VARIANTS
from .compare import per_instance
from .plan import PAPER_T2, PAPER_T3


def _stat(rows, key):
    vals = [r[key] for r in rows if r[key] is not None]
    if not vals:
        return None, None
    return float(np.mean(vals)), (float(np.std(vals)) if len(vals) > 1 else None)


def _cell(rows, key, nd=1):
    m, s = _stat(rows, key)
    if m is None:
        return "-"
    return f"{m:.{nd}f}" + (f" ± {s:.{nd}f}" if s is not None else "")


def _finish(plt, path: Path) -> None:
    plt.legend(fontsize=8)
    plt.grid(alpha=0.3)
    plt.tight_layout()
    plt.savefig(path, dpi=120)
    plt.close()


def _plots(out: Path, summary: dict) -> list[str]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    res, grid = summary["results"], summary["grid"]
    if not grid:
        return []
    paths = []
    for key, label, fig in (("auc_add_s", "AUC of ADD-(S)", "figure5_auc_adds_vs_sigma_t.png"),
                            ("add_s", "ADD-(S)", "figure6_adds_vs_sigma_t.png")):
        plt.figure(figsize=(5, 3.6))
        for sr in sorted({g[0] for g in grid}):
            pts = sorted((t, _stat(res[n], key)[0]) for r, t, n in grid if r == sr)
            plt.plot([p[0] for p in pts], [p[1] for p in pts], marker="o", label=f"σR = {sr:g}°")
        ii = _stat(res["II"], key)[0]
        if ii is not None:
            plt.axhline(ii, color="k", lw=1.2, label="II (fixed markers)")
        plt.xlabel("σt (mm)")
        plt.ylabel(label)
        _finish(plt, out / fig)
        paths.append(fig)
    return paths


def _curves(out: Path, summary: dict) -> list[str]:
    """ADD-(S) accuracy vs threshold (mm) per training variant, mean over seeds: one figure per test split."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    res = summary["results"]
    thr = np.linspace(0, 100, 201)
    paths = []
    for fig, labels, title in (("curves_markerless_test.png", ["I", "II", "III", "IV", "V", "mean pose"],
                                "markerless test images"),
                               ("curves_marker_test.png", ["VI", "VII"], "test images with markers")):
        labels = [v for v in labels if v in res]
        if not labels:
            continue
        plt.figure(figsize=(5.2, 3.8))
        for v in labels:
            _, errs, _ = per_instance(res[v])
            acc = [(errs < t).mean(axis=1).mean() * 100 for t in thr]
            plt.plot(thr, acc, label=v, lw=1.4, ls="--" if v == "mean pose" else "-")
        plt.xlabel("ADD-(S) threshold (mm)")
        plt.ylabel("accuracy (%)")
        plt.title(f"Trained on each variant, {title}", fontsize=9)
        _finish(plt, out / fig)
        paths.append(fig)
    return paths


def _ci(d: dict) -> str:
    return f"{d['diff']:+.1f} [{d['lo']:+.1f}, {d['hi']:+.1f}]"


def _ordering_table(comparisons: list[dict]) -> list[str]:
    """The orderings with both metrics' CIs and verdicts, then what scale would decide each."""
    lines = ["| ordering | the paper's claim | ΔADD-(S) [95 % CI] | ΔAUC of ADD-(S) [95 % CI] | McNemar p "
             "(A only / B only) | verdict on ADD-(S) | verdict on AUC of ADD-(S) |", "|---|---|---|---|---|---|---|"]

    def named(c, metric):
        d = c[metric] if "verdict" in c[metric] else {"verdict": c["verdict"]}  # studies written before per-metric verdicts
        ch = d.get("chain_verdict", c.get("chain_verdict") if metric == "add_s" else None)
        return d["verdict"] + (f" (chain II < V < IV: {ch})" if ch else "")
    for c in comparisons:
        lines.append(f"| {c['a']} {c['relation']} {c['b']} | {c['what']} | {_ci(c['add_s'])} | {_ci(c['auc_add_s'])} | "
                     f"{c['mcnemar_p']:.3g} ({c['discordant'][0]} / {c['discordant'][1]}) | {named(c, 'add_s')} | "
                     f"{named(c, 'auc_add_s')} |")
    lines += ["", f"Differences are A - B in points on the same {comparisons[0]['instances'] if comparisons else 0} "
              f"test instances, averaged over seeds; the CI resamples test instances (paired) and seeds (10,000 "
              f"bootstrap draws): jointly where both variants have the same seeds, since seed s of every dataset "
              f"starts from the same weights and sees the same samples in the same order, so the part of a "
              f"seed's effect they share cancels (seeds matched); each variant's own otherwise. `holds`: the whole "
              f"CI is on the paper's side of 0; `reversed`: the whole CI is on the other side; `~` holds when the CI lies within ±5 points. McNemar's exact test "
              f"pairs seed s of A with seed s of B on each instance."]
    return lines + _power(comparisons)


def _orderings(summary: dict) -> list[str]:
    res = summary["results"]
    lines = _ordering_table(summary.get("comparisons", []))
    if "mean pose" in res and "I" in res:
        a, b = _stat(res["I"], "auc_add_s")[0], _stat(res["mean pose"], "auc_add_s")[0]
        lines += ["", f"The estimator trained on I {'beats' if a > b else 'does not beat'} the training set's mean "
                      f"pose: AUC of ADD-(S) {a:.1f} vs {b:.1f}, ADD-(S) {_stat(res['I'], 'add_s')[0]:.1f} vs "
                      f"{_stat(res['mean pose'], 'add_s')[0]:.1f}" + ("" if a > b else " (too little data or training "
                                                                       "for this scale)") + "."]
    return lines


def _power(comparisons: list[dict]) -> list[str]:
    """What scale would decide each ordering: Var(diff) split into test instances and seeds, and the
    instances (at these seeds) or seeds (at these instances) at which a difference this size is decided."""
    rows = [(c, m) for c in comparisons for m in ("add_s", "auc_add_s") if "power" in c[m]]
    if not rows:
        return []
    lines = ["", "### What scale would decide each ordering", "",
             "| ordering | metric | seeds (A / B) | Δ | SE | Var from test instances | Var from seeds | test instances "
             "to decide (at these seeds) | seeds per variant to decide (at these instances) | cheapest scale that "
             "decides it (this machine) |", "|---|---|---|---|---|---|---|---|---|---|"]
    sources = set()
    for c, m in rows:
        p = c[m]["power"]
        sources.add(p["seed_part"])
        if not p.get("decidable", True):
            need_n = need_s = "never: no difference" if c["relation"] == ">" else "never: the difference exceeds the margin"
        else:
            need_n = f"{p['need_instances']:,}" if p["need_instances"] else "none: the seed part alone is too large"
            need_s = f"{p['need_seeds']}" if p["need_seeds"] else "none (over 1000, or the instance part alone is too large)"
        share = p["var_instances"] + p["var_seeds"]
        seeds = " / ".join(map(str, c.get("seeds", p["seeds"]))) + (", matched" if c.get("seeds_matched") else "")
        lines.append(f"| {c['a']} {c['relation']} {c['b']} | {'ADD-(S)' if m == 'add_s' else 'AUC of ADD-(S)'} | {seeds} | "
                     f"{p['diff']:+.1f} | {p['se']:.2f} | {p['var_instances']:.2f} ({100 * p['var_instances'] / share if share else 0:.0f} %) | "
                     f"{p['var_seeds']:.2f} ({100 * p['var_seeds'] / share if share else 0:.0f} %) | {need_n} | {need_s} | "
                     f"{_scale_cell(c[m])} |")
    if any("cheapest" in c[m] for c, m in rows):
        lines += ["", "Cheapest scale: the test instances and seeds per variant (both variants of the ordering "
                  "take them, a one-seed variant too) of the least costly study that decides it, costed with this "
                  "study's own step times (seconds per test instance for rendering, predicting and scoring it, per "
                  "seed for training one model of each variant trained with several, and the rest as it took "
                  f"here); from {MIN_SEEDS} (one seed cannot measure the seed part its own CI would leave out) "
                  f"up to {SCALE_SEARCH_SEEDS} seeds are searched."
                  + (" An ordering with a one-seed variant is costed with its seeds matched, as they would be, and the "
                     "seed part of its difference taken as the mean of the matched orderings'."
                     if any(c[m]["power"].get("plan") for c, m in rows) else "")]
    lines += ["", "Decided: the 95 % CI excludes 0 for `>`, lies within ±5 points for `~`, for a true difference "
              "of the size observed (normal approximation, `datagen.pose.power`). Variance in points²; the seed "
              "part falls only with more trained models, the instance part with more test views; with seeds "
              "matched it is the variance of the seed-by-seed difference, without the effect the seeds share."
              + (" A variant with one seed is given the mean seed variance of the variants with several."
                 if "borrowed" in sources else "")
              + (" No variant has several seeds, so the seed part is unknown and taken as 0 where a variant has "
                 "one: those scales are lower bounds (run --seeds 2 or more)." if "unknown" in sources else "")]
    return lines


def _scale_cell(row: dict) -> str:
    """'-' where no cost model applies (real test images are not rendered; studies from before it)."""
    if "cheapest" not in row:
        return "-"
    found = row["cheapest"]
    if found:
        seeds = f"{found['seeds']} seed{'s' if found['seeds'] > 1 else ''}"
        return f"{found['instances']:,} instances x {seeds} (~{found['seconds'] / 3600:.1f} h)"
    return "never" if not row["power"].get("decidable", True) else f"none up to {SCALE_SEARCH_SEEDS} seeds"


def write_report(out: Path, summary: dict) -> None:
    res = summary["results"]
    sc = summary["settings"]
    lines = [f"# Marker study ({summary['scale']} scale)", "",
             f"Recipe {summary['recipe']}; {sc['scenes'] or 'recipe'} scenes x {sc['views'] or 'recipe'} views for "
             f"training, {sc['test_scenes']} x {sc['test_views']} markerless test views; {summary['seeds']} seed(s); "
             f"{sc['epochs']} epochs of the built-in estimator (`{summary.get('estimator', 'gdr')}`). Numbers are mean ± "
             f"std over seeds; the paper's (GDR-Net on 20k teabox images) are beside them."
             + (f" The noise grid is thinned to sigma 0 and the paper's thresholds, {summary.get('grid_seeds', 1)} "
                f"seed each, to fit the scale." if sc.get("grid") == "thresholds" else "")
             + (f" {', '.join(sc['one_seed'])} with one seed only, to fit the scale."
                if sc.get("one_seed") and summary["seeds"] > 1 else ""), "",
             "## Table 2: trained on each variant, tested without markers", "",
             "| | dataset | AUC of ADD-S | AUC of ADD-(S) | ADD-(S) | rot err (deg) | trans err (mm) | paper AUC ADD-S / AUC ADD-(S) / ADD-(S) |",
             "|---|---|---|---|---|---|---|---|"]
    names = {"I": "w/o marker", "II": "w marker", "III": "inpainting", "IV": "marker aug.", "V": "aug. + marker",
             "VI": "w/o marker", "VII": "w marker", "mean pose": "training mean pose (floor)"}
    names.update({f"III-{b}": f"inpainting ({b})" for b in summary.get("removers", [])})
    for v in ("I", "II", "III", *(f"III-{b}" for b in summary.get("removers", [])), "IV", "V", "mean pose"):
        if v in res:
            rows = res[v]
            p = PAPER_T2.get(v)
            lines.append(f"| {v if v != 'mean pose' else '-'} | {names[v]} | {_cell(rows, 'auc_adds')} | "
                         f"{_cell(rows, 'auc_add_s')} | {_cell(rows, 'add_s')} | {_cell(rows, 'rot_err_deg', 2)} | "
                         f"{_cell(rows, 'trans_err_mm', 2)} | {' / '.join(map(str, p)) if p else '-'} |")
    if summary.get("external"):
        lines += ["", "## External trainers (their results CSVs, evaluated here)", "",
                  "| trainer | trained on | AUC of ADD-S | AUC of ADD-(S) | ADD-(S) | rot err (deg) | trans err (mm) |",
                  "|---|---|---|---|---|---|---|"]
        for e in summary["external"]:
            lines.append(f"| {e['trainer']} | {e['variant']} | {_cell([e], 'auc_adds')} | {_cell([e], 'auc_add_s')} | "
                         f"{_cell([e], 'add_s')} | {_cell([e], 'rot_err_deg', 2)} | {_cell([e], 'trans_err_mm', 2)} |")
    lines += ["", "## Table 3: tested on images with markers", "",
              "| | trained on | AUC of ADD-S | AUC of ADD-(S) | ADD-(S) | paper |", "|---|---|---|---|---|---|"]
    for v in ("VI", "VII"):
        if v in res:
            lines.append(f"| {v} | {names[v]} | {_cell(res[v], 'auc_adds')} | {_cell(res[v], 'auc_add_s')} | "
                         f"{_cell(res[v], 'add_s')} | {' / '.join(map(str, PAPER_T3[v]))} |")
    if summary["grid"]:
        lines += ["", "## Label noise (Figures 5 and 6): AUC of ADD-(S) / ADD-(S)", "",
                  "| σR \\ σt (mm) | " + " | ".join(f"{t:g}" for t in sorted({g[1] for g in summary["grid"]})) + " |",
                  "|---|" + "---|" * len({g[1] for g in summary["grid"]})]
        at = {(r, t): n for r, t, n in summary["grid"]}
        for sr in sorted({g[0] for g in summary["grid"]}):
            cells = [f"{_cell(res[at[sr, t]], 'auc_add_s')} / {_cell(res[at[sr, t]], 'add_s')}"
                     if (sr, t) in at else "-" for t in sorted({g[1] for g in summary["grid"]})]
            lines.append(f"| {sr:g}° | " + " | ".join(cells) + " |")
        for p in _plots(out, summary):
            lines += ["", f"![{p}]({p})"]
    lines += ["", "## Do the paper's orderings hold? (ADD-(S) success, paired on the same test instances)", ""]
    lines += _orderings(summary)
    for r in summary.get("real_tests", []):
        lines += ["", f"## Real test images: {r['root']}:{r['split']}", "",
                  f"{r['instances']} instances of the study's objects in {r['images']} images (their object ids -> "
                  f"ours: {', '.join(f'{a} -> {b}' for a, b in r['matched'].items())}); boxes from its "
                  f"scene_gt_info.json (oracle detector).", "",
                  "| | trained on | AUC of ADD-S | AUC of ADD-(S) | ADD-(S) | rot err (deg) | trans err (mm) |",
                  "|---|---|---|---|---|---|---|"]
        for v in (*VARIANTS, *(f"III-{b}" for b in summary.get("removers", []))):
            if v in r["results"]:
                rows = r["results"][v]
                lines.append(f"| {v} | {names[v]} | {_cell(rows, 'auc_adds')} | {_cell(rows, 'auc_add_s')} | "
                             f"{_cell(rows, 'add_s')} | {_cell(rows, 'rot_err_deg', 2)} | {_cell(rows, 'trans_err_mm', 2)} |")
        lines += ["", "Orderings on the real images:", ""] + _ordering_table(r.get("comparisons", []))
    curves = _curves(out, summary)
    if curves:
        lines += ["", "## Accuracy vs threshold", ""] + [f"![{p}]({p})" for p in curves]
    if summary.get("step_seconds"):
        lines += ["", "## Time per step (summed over every run of this study folder)", "", "| step | seconds |",
                  "|---|---|"]
        lines += [f"| {k} | {v:.0f} |" for k, v in summary["step_seconds"].items()]
        ts = [x for v in summary.get("train_seconds", {}).values() for x in v if x]
        if ts:
            lines.append(f"| training, per model (mean of {len(ts)}, each over all its runs) | {np.mean(ts):.0f} |")
        cost = summary.get("cost_model") or {}
        if cost.get("train_s", 0) > summary["step_seconds"].get("train", 0) + 1:
            lines += ["", f"Training was interrupted and resumed (a killed run records no step time): from the "
                          f"models' own times, {cost['jobs']} at a time, it took about {cost['train_s']:.0f} s, the "
                          f"figure the cheapest scales are costed with."]
    lines += ["", "Every number above is reproduced by `datagen evaluate --dataset D --split test --results CSV` "
              "on the CSVs in `results/` (the paths are in study.json)."]
    write_bytes_atomic(out / "report.md", ("\n".join(lines) + "\n").encode())
