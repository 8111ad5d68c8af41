"""`datagen study`: the whole marker study in one command, with every finished step reused.

render train + test -> variants I-V -> noise grid on I -> train one model per dataset and seed ->
predict on the markerless test split (and I, II on the marker test split: the paper's Table 3) ->
evaluate -> STUDY/report.md with tables, plots and a reading of the paper's orderings.
"""
from __future__ import annotations

import contextlib
import functools
import time
from pathlib import Path

import numpy as np

from . import interrupt
from .errors import DatagenError
from .pose.evaluate import evaluate_files
from .fileio import read_json, write_bytes_atomic, write_json_atomic
from .guard import check_out, record_path
from .perturb import PAPER_GRID, noise_name, perturb_grid
from .pose.power import MIN_SEEDS, SCALE_SEARCH_SEEDS, Components, cheapest_scale, power, seed_components
from .pose.realtest import build_view, match_objects, parse_spec
from .pose.stats import combine, compare, instance_values, per_instance_errors, verdict
from .pose.train import predict, train
from .render.runner import render_dataset
from .variants import VARIANTS, build_variants, iii_backend

# one CPU afternoon on 2 cores: 500 training images from 100 scenes, 1000 markerless test instances
# from 500 other scenes (one instance = 0.1 %; a test view costs ~1.3 s and a scene ~1.2 s more at
# 256x192 and 4 samples, so the 800 views over the first 200 add ~25 min and shrink the seeds x
# instances part of the CI's variance 5-fold); 180 gdr epochs (~22 min per model, two at a time: ~11
# min each): I-IV with 3 seeds, V and the noise grid (thinned to the paper's thresholds) with one,
# 15 models in ~2.8 h (~5 h on a slower machine: docs/pose-and-study.md, 'Step costs')
_SMALL = dict(scenes=100, views=5, test_scenes=500, test_views=2, resolution=(256, 192), samples=4, epochs=180,
              seeds=3, grid="thresholds", one_seed=("V",))
SCALES = {
    "tiny": dict(scenes=3, views=2, test_scenes=2, test_views=2, resolution=(160, 120), samples=2, epochs=4, seeds=1,
                 grid="full"),
    "small": _SMALL,
    # one CPU night on 2 cores (~8 h): small's data (so a small study folder grows into it, its render,
    # variants and models reused) with 5 seeds of every variant I-V. The small study's power figures put
    # most of an ordering's variance in the seeds (docs/pose-and-study.md: 75-94 % on ADD-(S) at 1000 instances x 3
    # seeds), so seeds, not test views, buy decisions; V gets them too, for II < V < IV.
    "medium": dict(_SMALL, seeds=5, one_seed=()),
    "paper": dict(scenes=None, views=None, test_scenes=500, test_views=2, resolution=None, samples=None, epochs=40,
                  seeds=3, grid="full"),
}
# The paper's Tables 2 and 3 (teabox, GDR-Net): AUC of ADD-S, AUC of ADD-(S), ADD-(S)
PAPER_T2 = {"I": (97.1, 90.0, 84.8), "II": (96.2, 87.8, 76.6), "III": (97.0, 90.0, 84.8), "IV": (97.0, 89.8, 84.2),
            "V": (96.7, 88.8, 80.0)}
PAPER_T3 = {"VI": (96.4, 88.3, 77.7), "VII": (97.5, 91.0, 87.1)}
KEYS = ("auc_adds", "auc_add_s", "add_s", "rot_err_deg", "trans_err_mm")
# the thinned grid: sigma 0 (variant I) and the paper's thresholds, one seed each
THRESHOLD_GRID = [(2.5, 0.0), (0.0, 4.0)]


def _csv_name(dataset: str, seed: int, split: str) -> str:
    return f"datagenposeS{seed}_{dataset.replace('.', 'p').replace('-', '_')}-{split}.csv"  # BOP: METHOD_DATASET-SPLIT


class _Steps:
    """Wall time per study step, summed over every run of the study folder (kept in `file`): a
    study interrupted and resumed reports what its steps cost in all, not only the last run's
    (where reused steps take ~0 s)."""

    def __init__(self, file: Path):
        self.file = file
        self.times: dict[str, float] = dict(read_json(file).get("seconds", {})) if file.is_file() else {}

    @contextlib.contextmanager
    def __call__(self, name):
        t0 = time.perf_counter()
        try:
            yield
        except DatagenError:  # a refused step: nothing recorded, so a refused study writes nothing
            raise
        except BaseException:
            self._add(name, t0)
            raise
        self._add(name, t0)

    def _add(self, name: str, t0: float) -> None:
        self.times[name] = self.times.get(name, 0.0) + time.perf_counter() - t0
        write_json_atomic(self.file, {"seconds": self.times})


def _default_jobs(device: str) -> int:
    """Two models at once on a CPU: two 1-thread trainings on 2 cores do 1.26x the epochs of one
    2-thread training (7.3 vs 4.6 s per epoch each, small scale); one on a GPU."""
    import os

    from .pose.train import pick_device
    return 2 if str(pick_device(device)) == "cpu" and (os.cpu_count() or 1) >= 2 else 1


def _train_worker_init(threads: int, parent: int) -> None:
    import torch
    interrupt.worker_init(parent)
    torch.set_num_threads(threads)


def _train_job(ds, run, seed, kw) -> None:
    train(ds, run, seed=seed, progress=False, **kw)


def _train_parallel(runs: list, jobs: int, kw: dict) -> None:
    """Train `runs` (dataset, run folder, seed) in `jobs` spawned processes, in order; a failure
    stops the study with its message (the other runs' checkpoints are kept and resume). Ctrl-C kills
    the trainings at once (each checkpoint is renamed into place whole, so they resume)."""
    import os
    from concurrent.futures import ProcessPoolExecutor
    threads = max(1, (os.cpu_count() or 1) // jobs)
    print(f"training {len(runs)} models, {jobs} at a time, {threads} thread(s) each", flush=True)
    with interrupt.hard(), ProcessPoolExecutor(max_workers=jobs, mp_context=interrupt.spawn_context(),
                                               initializer=_train_worker_init, initargs=(threads, os.getpid())) as pool:
        futs = [pool.submit(_train_job, ds, run, seed, kw) for ds, run, seed in runs]
        try:
            for f in futs:
                f.result()
        except BaseException:
            pool.shutdown(wait=False, cancel_futures=True)
            raise


def _grid_points(sc: dict) -> list[tuple[float, float]]:
    if sc["grid"] == "full":
        return [(r, t) for r in PAPER_GRID["sigma_r"] for t in PAPER_GRID["sigma_t"]]
    return [(0.0, 0.0)] + THRESHOLD_GRID


def _check_external(external: list[tuple[str, str, str]], sc: dict, noise: bool) -> None:
    """--external names a dataset of this study and a file, checked before the study starts, not after it."""
    names = list(VARIANTS) + ([noise_name(r, t) for r, t in _grid_points(sc) if (r, t) != (0.0, 0.0)] if noise else [])
    for label, variant, csv in external:
        if variant not in names:
            raise DatagenError(f"--external {label}:{variant}={csv}: unknown variant '{variant}' "
                               f"(choose from {', '.join(names)})")
        if not Path(csv).is_file():
            raise DatagenError(f"--external {label}:{variant}={csv}: results file not found")


def run_study(recipe: str | Path, out: str | Path, scale: str = "tiny", seeds: int | None = None, device: str = "auto",
              progress: bool = True, noise: bool = True, external: list[tuple[str, str, str]] | None = None,
              estimator: str = "gdr", prepare_only: bool = False, twins: str | None = None,
              jobs: int | None = None, real_tests: list[str] | None = None, removers: list[str] | None = None) -> dict:
    """`external`: (trainer label, variant, results CSV) of an external trainer (GDR-Net, ZebraPose, ...)
    trained on that variant (or its `datagen export`, ids unchanged) and tested on the markerless
    test split; its numbers go in the report beside the built-in estimator's. `jobs`: models trained
    at once, each with cores // jobs threads (default: 2 on a CPU with 2 or more cores, else 1).
    `real_tests`: DIR[:SPLIT] of real BOP test splits every model of I-V is also tested on
    (datagen.pose.realtest), with the same tables and paired comparisons. `removers`: inpainting backends
    (e.g. learned) that also build a variant III of their own, `III-<backend>`, trained and compared
    with III (the default backend's) and with I: whether better removal changes what the estimator learns."""
    if scale not in SCALES:
        raise DatagenError(f"--scale must be one of {list(SCALES)}, got '{scale}'")
    sc = SCALES[scale]
    seeds = sc["seeds"] if seeds is None else seeds
    if not 1 <= seeds <= 100:  # each seed trains every dataset of the study once more
        raise DatagenError(f"--seeds must be >= 1 and at most 100 (training seeds per dataset), got {seeds}")
    if jobs is not None and not 1 <= jobs <= 256:
        raise DatagenError(f"--jobs must be >= 1 and at most 256 (models trained at once), got {jobs}")
    reals = [parse_spec(r) for r in real_tests or []]
    _check_reals(real_tests or [], reals)
    out_path = Path(out)
    own = iii_backend(out_path / "render", out_path / "variants", None, None)[0]  # the backend of the study's III
    removers = _check_removers(removers or [], own)
    if device in ("auto", "cpu", "cuda"):  # training's device, checked before the first render
        from .pose.train import pick_device
        pick_device(device)
    if reals:  # objects matched before any work (against the recipe's library, which the datasets' models come from)
        from .objects import ObjectLibrary
        from .recipe import load_recipe
        rc = load_recipe(recipe)
        lib = ObjectLibrary(rc.objects.models_dir)
        targets = {lib.resolve(t.object) for t in rc.objects.targets}
        for root, _ in reals:
            match_objects(lib.dir, root / "models", targets)
    out = check_out(out, "--out", inputs=tuple(r for r, _ in reals))
    _check_external(external or [], sc, noise)
    steps = _Steps(out / "study_steps.json")
    render_dir = out / "render"
    common = dict(resolution=sc["resolution"], samples=sc["samples"], progress=progress, sheet=False,
                  device=device, twins=twins)
    device = device if device in ("auto", "cpu", "cuda") else "auto"  # torch's device for training
    with steps("render train"):
        render_dataset(recipe, render_dir, scenes=sc["scenes"], views=sc["views"], **common)
    from .recipe import load_recipe
    base_seed = load_recipe(recipe).render.seed
    with steps("render test"):
        render_dataset(recipe, render_dir, split="test", scenes=sc["test_scenes"], views=sc["test_views"],
                       seed=base_seed + 1000, **common)
    vdir = out / "variants"
    with steps("variants (masks, inpainting, I-V)"):
        build_variants(render_dir, vdir, progress=progress)
    datasets = {v: vdir / v for v in VARIANTS}
    n_seeds = {v: 1 if v in sc.get("one_seed", ()) else seeds for v in VARIANTS}
    for b in removers:  # III again, removed by another backend, from a linked view of the same render
        with steps(f"variant III-{b}"):
            datasets[f"III-{b}"] = _removal_variant(render_dir, out, b, progress)
        n_seeds[f"III-{b}"] = n_seeds["III"]
    grid = []
    if noise:
        ndir = out / "noise"
        points = _grid_points(sc)
        with steps("noise"):
            perturb_grid(vdir / "I", ndir, sorted({r for r, _ in points}), sorted({t for _, t in points}),
                         seed=base_seed, points=points)
        for r, t in points:
            name = noise_name(r, t)
            grid.append((r, t, name))
            if (r, t) != (0.0, 0.0):  # sigma 0 is exactly variant I
                datasets[name] = ndir / name
                n_seeds[name] = 1 if sc["grid"] == "thresholds" else seeds
    if prepare_only:  # the data of the study, for `datagen bench-pose` or training elsewhere
        return {"datasets": {k: str(v) for k, v in datasets.items()}, "step_seconds": steps.times}
    results: dict = {}
    rdir, cdir = out / "runs", out / "results"
    cdir.mkdir(parents=True, exist_ok=True)
    cache = out / "cache" / "coords"  # the ray-cast targets: I-V and the noise grid share most labels
    train_s: dict[str, list[float]] = {}
    # seed-major: every dataset's first model before any second seed, so an interrupted study
    # (it resumes) already holds one complete comparison
    order = [(s, n) for s in range(max(n_seeds.values())) for n in datasets if s < n_seeds[n]]
    kw = dict(epochs=sc["epochs"], device=device, estimator=estimator, coords_cache=cache)
    jobs = _default_jobs(device) if jobs is None else jobs
    todo = [(datasets[n], rdir / n / f"seed{s}", s) for s, n in order if not (rdir / n / f"seed{s}" / "model.pt").is_file()]
    if jobs > 1 and len(todo) > 1:
        with steps("train"):
            _train_parallel(todo, jobs, kw)
    for s, name in order:
        ds = datasets[name]
        run = rdir / name / f"seed{s}"
        with steps("train"):  # finds a run trained above finished
            rec = train(ds, run, seed=s, progress=progress, **kw)
        train_s.setdefault(name, []).append(rec.get("seconds", 0.0))
        evals = [("test", name)]
        if name in ("I", "II"):
            evals.append(("test_marker", {"I": "VI", "II": "VII"}[name]))
        for split, label in evals:
            csv = cdir / _csv_name(name, s, split)
            with steps("predict"):
                if not csv.is_file() or csv.stat().st_mtime < (run / "model.pt").stat().st_mtime:
                    predict(run, ds, csv, split=split, device=device)
            with steps("evaluate"):
                res = evaluate_files(ds, split, csv)
            results.setdefault(label, []).append({k: res["overall"][k] for k in KEYS} |
                                                 {"csv": str(csv), "dataset": str(ds), "split": split, "seed": s})
    # the floor: the training set's mean pose, from variant I's first run
    csv = cdir / _csv_name("meanpose", 0, "test")
    if not csv.is_file() or csv.stat().st_mtime < (rdir / "I" / "seed0" / "model.pt").stat().st_mtime:
        predict(rdir / "I" / "seed0", datasets["I"], csv, split="test", baseline="mean")
    res = evaluate_files(datasets["I"], "test", csv)
    results["mean pose"] = [{k: res["overall"][k] for k in KEYS} |
                            {"csv": str(csv), "dataset": str(datasets["I"]), "split": "test", "seed": 0}]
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
    real = []
    for root, split in reals:
        with steps("real test"):
            real.append(_real_test(root, split, out, datasets, order, rdir, cdir, device))
    with steps("statistics and report"):
        comparisons = compare_orderings(results, grid, removers)
        for r in real:
            r["comparisons"] = compare_orderings(r["results"], [], removers)
        cost = _cost_model(steps.times, comparisons, order, n_seeds, train_s, jobs)
        add_cheapest_scales(comparisons, cost)
    from .pose.gdr import DEFAULT_SOLVER
    summary = {"recipe": str(recipe), "scale": scale, "seeds": seeds,
               "estimator": estimator + (f", solver {DEFAULT_SOLVER}" if estimator == "gdr" else ""), "settings": sc,
               "results": results, "grid": [[r, t, n] for r, t, n in grid], "external": ext,
               "comparisons": comparisons, "cost_model": cost, "real_tests": real, "removers": removers, "grid_seeds": 1 if sc["grid"] == "thresholds" else seeds,
               "train_seconds": train_s, "step_seconds": {k: round(v, 1) for k, v in steps.times.items()}}
    write_json_atomic(out / "study.json", summary)
    write_report(out, summary)
    return summary


def _check_removers(removers: list[str], own: str) -> list[str]:
    """`own`: the backend of the study's III (learned, or what an older study's III was made with)."""
    from .inpaint.backends import BACKENDS
    for b in removers:
        if b not in BACKENDS or b == own:
            raise DatagenError(f"--compare-remover {b}: choose an inpainting backend other than the study's own "
                               f"III ({own}): one of {sorted(set(BACKENDS) - {own})}")
    if len(set(removers)) != len(removers):
        raise DatagenError(f"--compare-remover: {removers} names a backend twice")
    if "lama" in removers:  # refused now, not after the renders and variants
        raise DatagenError("--compare-remover lama: the study takes no LaMa weights (--lama-weights; they are never "
                           "downloaded), so it cannot build III-lama; compare LaMa on a render with `datagen fidelity "
                           "DATASET --out DIR --backends lama,fsr --lama-weights FILE`, or compare another backend here (e.g. fsr)")
    if "learned" in removers or own == "learned":  # the shipped model must be built and sound before any work
        from .inpaint.learned import DEFAULT_MODEL, load_remover
        load_remover(DEFAULT_MODEL, "cpu")
    return removers


def _check_reals(specs: list[str], reals: list[tuple[Path, str]]) -> None:
    """Each real test split once: two that name the same split (or the same folder name and split, which
    the study's views and CSVs are named by) would be one test counted twice, or overwrite each other."""
    seen: dict[str, tuple[str, Path]] = {}
    for spec, (root, split) in zip(specs, reals):
        tag = "".join(ch for ch in f"{root.name}{split}" if ch.isalnum()) or "real"
        if tag in seen:
            first, first_root = seen[tag]
            if first_root == root.resolve():
                raise DatagenError(f"--real-test {spec}: the same split as --real-test {first}; give each real test "
                                   f"split once")
            raise DatagenError(f"--real-test {spec}: the same folder name and split as --real-test {first}, which name "
                               f"the study's views and results; link one under another name to test both")
        seen[tag] = (spec, root.resolve())


def _removal_variant(render_dir: Path, out: Path, backend: str, progress: bool) -> Path:
    """Variant III inpainted by `backend`: the render is mirrored by read-only links (images and labels
    shared, not copied) without its inpainted images and record, inpainted there (its masks made again,
    as the stage records stay with the render), and laid out as out/variants-<backend>/III. The view is
    made again when the render's scenes or recipe changed since."""
    import shutil

    from .links import link_tree
    view = out / f"render-{backend}"
    made_from = {"recipe": (render_dir / "recipe.yaml").read_text(),
                 "scenes": sorted(str(p.relative_to(render_dir)) for p in render_dir.glob("*/[0-9]*") if p.is_dir())}
    stamp = view / "view_of_render.json"  # written last: a view cut short, or of another render, is made again
    if not stamp.is_file() or read_json(stamp) != made_from:
        tmp = out / f".render-{backend}.tmp"
        if tmp.exists():
            shutil.rmtree(tmp)
        link_tree(render_dir, tmp, skip=lambda rel: rel.parts[0] == "inpaint.json" or
                  any(p.startswith("rgb_inpaint") for p in rel.parts))
        write_json_atomic(tmp / stamp.name, made_from)
        if view.exists():
            shutil.rmtree(view)
        tmp.rename(view)
    build_variants(view, out / f"variants-{backend}", inpaint_backend=backend, variants=("III",), progress=progress)
    return out / f"variants-{backend}" / "III"


def _real_test(root: Path, split: str, out: Path, datasets: dict, order: list, rdir: Path, cdir: Path,
               device: str) -> dict:
    """Every model of I-V (and III-<backend>) predicts the real split (through a view in our ids) and is
    evaluated on it."""
    tag = "".join(ch for ch in f"{root.name}{split}" if ch.isalnum()) or "real"
    view = out / "real" / tag
    info = build_view(datasets["I"], root, split, view)
    results: dict[str, list] = {}
    for s, name in order:
        if name not in VARIANTS and not name.startswith("III-"):  # the noise grid is not tested on real images
            continue
        run, csv = rdir / name / f"seed{s}", cdir / _csv_name(f"{name}real{tag}", s, split)
        if not csv.is_file() or csv.stat().st_mtime < max((run / "model.pt").stat().st_mtime,
                                                          record_path(view).stat().st_mtime):
            predict(run, view, csv, split=split, device=device)
        res = evaluate_files(view, split, csv)
        results.setdefault(name, []).append({k: res["overall"][k] for k in KEYS} |
                                            {"csv": str(csv), "dataset": str(view), "split": split, "seed": s})
    return {"root": str(root), "split": split, "view": str(view), **info, "results": results}


def _per_instance(rows: list[dict]):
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
        (ka, ea, da), (kb, eb, _) = _per_instance(ra), _per_instance(rb)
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


def _cost_model(times: dict, comparisons: list[dict], order: list, n_seeds: dict, train_s: dict | None = None,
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
             for _, e, d in [_per_instance(results[v])]]
    return tuple(float(np.mean(x)) for x in zip(*comps)) if comps else None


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
            _, errs, _ = _per_instance(res[v])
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
