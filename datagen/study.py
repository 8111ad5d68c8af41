"""`datagen study`: the whole marker study in one command, with every finished step reused.

render train + test -> variants I-V -> noise grid on I -> train one model per dataset and seed ->
predict on the markerless test split (and I, II on the marker test split: the paper's Table 3) ->
evaluate -> STUDY/report.md with tables, plots and a reading of the paper's orderings.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .errors import DatagenError
from .pose.evaluate import evaluate_files
from .fileio import write_bytes_atomic, write_json_atomic
from .guard import check_out
from .perturb import PAPER_GRID, noise_name, perturb_grid
from .pose.train import predict, train
from .render.runner import render_dataset
from .variants import VARIANTS, build_variants

SCALES = {
    "tiny": dict(scenes=3, views=2, test_scenes=2, test_views=2, resolution=(160, 120), samples=2, epochs=4),
    "small": dict(scenes=50, views=10, test_scenes=25, test_views=2, resolution=(256, 192), samples=4, epochs=150),
    "paper": dict(scenes=None, views=None, test_scenes=500, test_views=2, resolution=None, samples=None, epochs=40),
}
# The paper's Tables 2 and 3 (teabox, GDR-Net): AUC of ADD-S, AUC of ADD-(S), ADD-(S)
PAPER_T2 = {"I": (97.1, 90.0, 84.8), "II": (96.2, 87.8, 76.6), "III": (97.0, 90.0, 84.8), "IV": (97.0, 89.8, 84.2),
            "V": (96.7, 88.8, 80.0)}
PAPER_T3 = {"VI": (96.4, 88.3, 77.7), "VII": (97.5, 91.0, 87.1)}
KEYS = ("auc_adds", "auc_add_s", "add_s", "rot_err_deg", "trans_err_mm")


def _csv_name(dataset: str, seed: int, split: str) -> str:
    return f"datagenposeS{seed}_{dataset.replace('.', 'p')}-{split}.csv"


def run_study(recipe: str | Path, out: str | Path, scale: str = "tiny", seeds: int = 1, device: str = "auto",
              progress: bool = True, noise: bool = True, external: list[tuple[str, str, str]] | None = None) -> dict:
    """`external`: (trainer label, variant, results CSV) of an external trainer (GDR-Net, ZebraPose, ...)
    trained on that variant (or its `datagen export`, ids unchanged) and tested on the markerless
    test split; its numbers go in the report beside the built-in estimator's."""
    if scale not in SCALES:
        raise DatagenError(f"--scale must be one of {list(SCALES)}, got '{scale}'")
    sc = SCALES[scale]
    out = check_out(out, "--out")
    render_dir = out / "render"
    common = dict(resolution=sc["resolution"], samples=sc["samples"], progress=progress, sheet=False,
                  device=device)
    device = device if device in ("auto", "cpu", "cuda") else "auto"  # torch's device for training
    render_dataset(recipe, render_dir, scenes=sc["scenes"], views=sc["views"], **common)
    from .recipe import load_recipe
    base_seed = load_recipe(recipe).render.seed
    render_dataset(recipe, render_dir, split="test", scenes=sc["test_scenes"], views=sc["test_views"],
                   seed=base_seed + 1000, **common)
    vdir = out / "variants"
    build_variants(render_dir, vdir, progress=progress)
    datasets = {v: vdir / v for v in VARIANTS}
    grid = []
    if noise:
        ndir = out / "noise"
        perturb_grid(vdir / "I", ndir, PAPER_GRID["sigma_r"], PAPER_GRID["sigma_t"], seed=base_seed)
        for r in PAPER_GRID["sigma_r"]:
            for t in PAPER_GRID["sigma_t"]:
                name = noise_name(r, t)
                grid.append((r, t, name))
                if (r, t) != (0.0, 0.0):  # sigma 0 is exactly variant I
                    datasets[name] = ndir / name
    results: dict = {}
    rdir, cdir = out / "runs", out / "results"
    cdir.mkdir(parents=True, exist_ok=True)
    for name, ds in datasets.items():
        for s in range(seeds):
            run = rdir / name / f"seed{s}"
            train(ds, run, epochs=sc["epochs"], seed=s, device=device, progress=progress)
            evals = [("test", name)]
            if name in ("I", "II"):
                evals.append(("test_marker", {"I": "VI", "II": "VII"}[name]))
            for split, label in evals:
                csv = cdir / _csv_name(name, s, split)
                if not csv.is_file() or csv.stat().st_mtime < (run / "model.pt").stat().st_mtime:
                    predict(run, ds, csv, split=split, device=device)
                res = evaluate_files(ds, split, csv)
                results.setdefault(label, []).append({k: res["overall"][k] for k in KEYS} |
                                                     {"csv": str(csv), "dataset": str(ds), "split": split})
    # the floor: the training set's mean pose, from variant I's first run
    csv = cdir / _csv_name("meanpose", 0, "test")
    if not csv.is_file() or csv.stat().st_mtime < (rdir / "I" / "seed0" / "model.pt").stat().st_mtime:
        predict(rdir / "I" / "seed0", datasets["I"], csv, split="test", baseline="mean")
    res = evaluate_files(datasets["I"], "test", csv)
    results["mean pose"] = [{k: res["overall"][k] for k in KEYS} |
                            {"csv": str(csv), "dataset": str(datasets["I"]), "split": "test"}]
    for r, t, name in grid:
        if (r, t) == (0.0, 0.0):
            results[name] = results["I"]
    ext = []
    for label, variant, csv in external or []:
        if variant not in datasets:
            raise DatagenError(f"--external {label}:{variant}={csv}: unknown variant '{variant}' "
                               f"(choose from {', '.join(datasets)})")
        res = evaluate_files(datasets[variant], "test", csv)
        ext.append({"trainer": label, "variant": variant, "csv": str(csv), "dataset": str(datasets[variant]),
                    "split": "test"} | {k: res["overall"][k] for k in KEYS})
    summary = {"recipe": str(recipe), "scale": scale, "seeds": seeds, "settings": sc,
               "results": results, "grid": [[r, t, n] for r, t, n in grid], "external": ext}
    write_json_atomic(out / "study.json", summary)
    write_report(out, summary)
    return summary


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
        plt.legend(fontsize=8)
        plt.grid(alpha=0.3)
        plt.tight_layout()
        plt.savefig(out / fig, dpi=120)
        plt.close()
        paths.append(fig)
    return paths


def _orderings(res: dict) -> list[str]:
    # ADD-(S) separates the variants best (the paper's choice); when it is 0 everywhere (a model too
    # weak for the 0.1 d threshold), the AUC of ADD-(S) is compared instead
    primary = "add_s" if any((_stat(r, "add_s")[0] or 0) > 0 for r in res.values()) else "auc_add_s"
    label = {"add_s": "ADD-(S)", "auc_add_s": "AUC of ADD-(S)"}[primary]

    def m(name, key=primary):
        return _stat(res[name], key)[0] if name in res else None
    checks = [("I", "II", "markerless training beats training with fixed markers"),
              ("III", "II", "inpainting recovers from the markers"),
              ("IV", "II", "random markers are better than fixed ones"),
              ("V", "II", "half random markers still beat all fixed markers"),
              ("I", "V", "markerless beats the half/half mix"),
              ("VII", "VI", "on marker test images, the marker-trained model wins")]
    lines = []
    for a, b, what in checks:
        ma, mb = m(a), m(b)
        if ma is None or mb is None:
            continue
        held = "held" if ma > mb else ("tied" if ma == mb else "did not hold")
        lines.append(f"- {a} > {b} ({what}; the paper: yes): {held} here ({label} {ma:.1f} vs {mb:.1f}).")
    if "mean pose" in res and "I" in res:
        a, b = m("I", "auc_add_s"), m("mean pose", "auc_add_s")
        lines.append(f"- The estimator trained on I {'beats' if a > b else 'does not beat'} the training set's mean "
                     f"pose: AUC of ADD-(S) {a:.1f} vs {b:.1f}, ADD-(S) {m('I', 'add_s'):.1f} vs {m('mean pose', 'add_s'):.1f}"
                     + ("" if a > b else " (too little data or training for this scale)") + ".")
    grid = [n for n in res if n.startswith("noise")]
    if len(grid) > 1:
        vals = [m(n) for n in grid]
        lines.append(f"- Across the noise grid {label} spans {min(vals):.1f}-{max(vals):.1f}; with one seed, differences "
                     f"of that size between variants are not meaningful: use --seeds 3 or more.")
    return lines


def write_report(out: Path, summary: dict) -> None:
    res = summary["results"]
    sc = summary["settings"]
    lines = [f"# Marker study ({summary['scale']} scale)", "",
             f"Recipe {summary['recipe']}; {sc['scenes'] or 'recipe'} scenes x {sc['views'] or 'recipe'} views for "
             f"training, {sc['test_scenes']} x {sc['test_views']} markerless test views; {summary['seeds']} seed(s); "
             f"{sc['epochs']} epochs of the built-in estimator. Numbers are mean ± std over seeds; the paper's "
             f"(GDR-Net on 20k teabox images) are beside them.", "",
             "## Table 2: trained on each variant, tested without markers", "",
             "| | dataset | AUC of ADD-S | AUC of ADD-(S) | ADD-(S) | rot err (deg) | trans err (mm) | paper AUC ADD-S / AUC ADD-(S) / ADD-(S) |",
             "|---|---|---|---|---|---|---|---|"]
    names = {"I": "w/o marker", "II": "w marker", "III": "inpainting", "IV": "marker aug.", "V": "aug. + marker",
             "VI": "w/o marker", "VII": "w marker", "mean pose": "training mean pose (floor)"}
    for v in ("I", "II", "III", "IV", "V", "mean pose"):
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
        for sr in sorted({g[0] for g in summary["grid"]}):
            cells = [f"{_cell(res[n], 'auc_add_s')} / {_cell(res[n], 'add_s')}"
                     for r, t, n in sorted(summary["grid"], key=lambda g: g[1]) if r == sr]
            lines.append(f"| {sr:g}° | " + " | ".join(cells) + " |")
        for p in _plots(out, summary):
            lines += ["", f"![{p}]({p})"]
    lines += ["", "## Reading", ""] + _orderings(res)
    lines += ["", "Every number above is reproduced by `datagen evaluate --dataset D --split test --results CSV` "
              "on the CSVs in `results/` (the paths are in study.json)."]
    write_bytes_atomic(out / "report.md", ("\n".join(lines) + "\n").encode())
