"""Running a study: the jobs in order (render, variants, noise grid, training, prediction, evaluation),
each reused when done, with progress and parallel training."""
from __future__ import annotations

import contextlib
import time
from pathlib import Path

from .. import interrupt
from ..errors import DatagenError
from ..pose.evaluate import evaluate_files
from ..fileio import read_json, write_json_atomic
from ..guard import check_out, record_path
from ..perturb import noise_name, perturb_grid
from ..pose.realtest import build_view, match_objects, parse_spec
from ..pose.predict import predict
from ..pose.train import train
from ..render.runner import render_dataset
from ..variants import VARIANTS, build_variants, iii_backend
from .compare import add_cheapest_scales, compare_orderings, cost_model
from .plan import KEYS, SCALES, check_external, check_reals, check_removers, csv_name, grid_points
from .report import write_report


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

    from ..pose.weights import pick_device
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


def run_study(recipe: str | Path, out: str | Path, scale: str = "tiny", seeds: int | None = None, device: str = "auto",
              progress: bool = True, noise: bool = True, external: list[tuple[str, str, str]] | None = None,
              estimator: str = "gdr", prepare_only: bool = False, twins: str | None = None,
              jobs: int | None = None, real_tests: list[str] | None = None, removers: list[str] | None = None,
              augment: str = "basic") -> dict:
    """`external`: (trainer label, variant, results CSV) of an external trainer (GDR-Net, ZebraPose, ...)
    trained on that variant (or its `datagen export`, ids unchanged) and tested on the markerless
    test split; its numbers go in the report beside the built-in estimator's. `jobs`: models trained
    at once, each with cores // jobs threads (default: 2 on a CPU with 2 or more cores, else 1).
    `real_tests`: DIR[:SPLIT] of real BOP test splits every model of I-V is also tested on
    (datagen.pose.realtest), with the same tables and paired comparisons. `removers`: inpainting backends
    (e.g. learned) that also build a variant III of their own, `III-<backend>`, trained and compared
    with III (the default backend's) and with I: whether better removal changes what the estimator learns.
    `augment`: the training crops' policy (datagen.pose.augment); basic, with which the study's figures were
    measured and earlier studies resume, unless asked."""
    if scale not in SCALES:
        raise DatagenError(f"--scale must be one of {list(SCALES)}, got '{scale}'")
    sc = SCALES[scale]
    seeds = sc["seeds"] if seeds is None else seeds
    if not 1 <= seeds <= 100:  # each seed trains every dataset of the study once more
        raise DatagenError(f"--seeds must be >= 1 and at most 100 (training seeds per dataset), got {seeds}")
    if jobs is not None and not 1 <= jobs <= 256:
        raise DatagenError(f"--jobs must be >= 1 and at most 256 (models trained at once), got {jobs}")
    reals = [parse_spec(r) for r in real_tests or []]
    check_reals(real_tests or [], reals)
    out_path = Path(out)
    own = iii_backend(out_path / "render", out_path / "variants", None, None)[0]  # the backend of the study's III
    removers = check_removers(removers or [], own)
    if device in ("auto", "cpu", "cuda"):  # training's device, checked before the first render
        from ..pose.weights import pick_device
        pick_device(device)
    if reals:  # objects matched before any work (against the recipe's library, which the datasets' models come from)
        from ..objects import ObjectLibrary
        from ..recipe import load_recipe
        rc = load_recipe(recipe)
        lib = ObjectLibrary(rc.objects.models_dir)
        targets = {lib.resolve(t.object) for t in rc.objects.targets}
        for root, _ in reals:
            match_objects(lib.dir, root / "models", targets)
    out = check_out(out, "--out", inputs=tuple(r for r, _ in reals))
    check_external(external or [], sc, noise)
    steps = _Steps(out / "study_steps.json")
    render_dir = out / "render"
    common = dict(resolution=sc["resolution"], samples=sc["samples"], progress=progress, sheet=False,
                  device=device, twins=twins)
    device = device if device in ("auto", "cpu", "cuda") else "auto"  # torch's device for training
    with steps("render train"):
        render_dataset(recipe, render_dir, scenes=sc["scenes"], views=sc["views"], **common)
    from ..recipe import load_recipe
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
        points = grid_points(sc)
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
    kw = dict(epochs=sc["epochs"], device=device, estimator=estimator, coords_cache=cache, augment=augment)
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
            csv = cdir / csv_name(name, s, split)
            with steps("predict"):
                if not csv.is_file() or csv.stat().st_mtime < (run / "model.pt").stat().st_mtime:
                    predict(run, ds, csv, split=split, device=device)
            with steps("evaluate"):
                res = evaluate_files(ds, split, csv)
            results.setdefault(label, []).append({k: res["overall"][k] for k in KEYS} |
                                                 {"csv": str(csv), "dataset": str(ds), "split": split, "seed": s})
    # the floor: the training set's mean pose, from variant I's first run
    csv = cdir / csv_name("meanpose", 0, "test")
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
        cost = cost_model(steps.times, comparisons, order, n_seeds, train_s, jobs)
        add_cheapest_scales(comparisons, cost)
    from ..pose.gdr import DEFAULT_SOLVER
    summary = {"recipe": str(recipe), "scale": scale, "seeds": seeds,
               "estimator": estimator + (f", solver {DEFAULT_SOLVER}" if estimator == "gdr" else ""), "settings": sc,
               "results": results, "grid": [[r, t, n] for r, t, n in grid], "external": ext,
               "comparisons": comparisons, "cost_model": cost, "real_tests": real, "removers": removers, "grid_seeds": 1 if sc["grid"] == "thresholds" else seeds,
               "train_seconds": train_s, "step_seconds": {k: round(v, 1) for k, v in steps.times.items()}}
    write_json_atomic(out / "study.json", summary)
    write_report(out, summary)
    return summary


def _removal_variant(render_dir: Path, out: Path, backend: str, progress: bool) -> Path:
    """Variant III inpainted by `backend`: the render is mirrored by read-only links (images and labels
    shared, not copied) without its inpainted images and record, inpainted there (its masks made again,
    as the stage records stay with the render), and laid out as out/variants-<backend>/III. The view is
    made again when the render's scenes or recipe changed since."""
    import shutil

    from ..links import link_tree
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
        run, csv = rdir / name / f"seed{s}", cdir / csv_name(f"{name}real{tag}", s, split)
        if not csv.is_file() or csv.stat().st_mtime < max((run / "model.pt").stat().st_mtime,
                                                          record_path(view).stat().st_mtime):
            predict(run, view, csv, split=split, device=device)
        res = evaluate_files(view, split, csv)
        results.setdefault(name, []).append({k: res["overall"][k] for k in KEYS} |
                                            {"csv": str(csv), "dataset": str(view), "split": split, "seed": s})
    return {"root": str(root), "split": split, "view": str(view), **info, "results": results}
