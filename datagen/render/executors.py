"""Where scenes render: in this process, a local pool of worker processes (one GPU each) or a Ray
cluster; each job renders one scene into a temporary folder and renames it when whole."""
from __future__ import annotations

import itertools
import logging
import os
import resource
import shutil
import sys
from pathlib import Path

from .. import interrupt
from ..errors import DatagenError
from ..fileio import read_json
from ..geometry import Intrinsics
from ..guard import replace_dir, write_content_record
from ..objects import ObjectLibrary
from ..recipe import Recipe
from .root import scene_complete
from .scene_render import SceneRenderer

log = logging.getLogger("datagen.render")


_WORKER: dict = {}


def _render_job(job: dict) -> dict:
    """Render one scene into its folder (temporary folder, then rename). Runs in any process."""
    key = job["key"]
    r = _WORKER.get(key)
    if r is None:
        recipe = Recipe.model_validate_json(job["recipe"])
        _WORKER.clear()
        r = _WORKER[key] = SceneRenderer(recipe, ObjectLibrary(recipe.objects.models_dir), Intrinsics(*job["intr"]),
                                         job["threads"], _worker_device(job["device"], job["gpus"]))
    split_dir, s = Path(job["split_dir"]), job["scene_id"]
    final = split_dir / f"{s:06d}"
    if scene_complete(final):  # a retried task whose first try finished
        return {"scene_id": s, "timings": read_json(final / "scene_timings.json"), "pid": os.getpid()}
    tmp = split_dir / f".tmp_{s:06d}_{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        with interrupt.temporary(tmp):
            timings = r.render(s, job["split"], job["seed"], tmp)
            write_content_record(tmp, "render")  # what `datagen validate` compares: edits in place show
            # an incomplete folder left by an older version or a manual copy is replaced
            replace_dir(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    with open("/proc/self/statm") as f:  # resident set now, after the scene
        rss = int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    return {"scene_id": s, "timings": timings, "pid": os.getpid(), "rss_mb": rss,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}


_SLOT: list = [None]  # this worker's number in a local pool: which GPU it takes


def _worker_device(kind: str, gpus: list[int] | None):
    """The device of this process: in a local pool one GPU per worker (worker k takes the k-th, modulo),
    under Ray the GPUs Ray gave the task (it sets CUDA_VISIBLE_DEVICES), otherwise all of them."""
    from .devices import Device, choose
    dev = choose(kind, gpus)
    if _SLOT[0] is not None and dev.type != "CPU" and len(dev.ids) > 1:
        k = _SLOT[0] % len(dev.ids)
        dev = Device(dev.type, [dev.names[k]], [dev.ids[k]])
    return dev


def _worker_init(sys_path: list[str], counter, parent: int) -> None:
    interrupt.worker_init(parent)
    sys.path[:] = sys_path
    if counter is not None:
        with counter.get_lock():
            _SLOT[0] = counter.value
            counter.value += 1


def _run_local_pool(jobs, workers, max_scenes, on_done, retries=3):
    """Scenes in `workers` spawned processes (each its own bpy), each replaced after `max_scenes`.

    Jobs are taken from the iterable as workers free up (2 per worker in flight), so memory stays flat
    however many scenes the split has. A worker that dies (killed, out of memory) breaks the pool; the
    scenes in flight are submitted again to a new pool, up to `retries` times.
    """
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
    from concurrent.futures.process import BrokenProcessPool
    from .. import SYS_PATH_BEFORE_BPY
    jobs = iter(jobs)
    retry: list[dict] = []  # the unfinished jobs of a pool that broke, submitted first
    tries = 0
    ctx = interrupt.spawn_context()
    counter = ctx.Value("i", 0)
    init = (SYS_PATH_BEFORE_BPY, counter, os.getpid())
    while True:
        broken = False
        with ProcessPoolExecutor(max_workers=workers, mp_context=ctx, max_tasks_per_child=max_scenes,
                                 initializer=_worker_init, initargs=init) as pool:
            inflight: dict = {}

            def fill():
                while not broken and len(inflight) < 2 * workers:
                    j = retry.pop() if retry else next(jobs, None)
                    if j is None:
                        return
                    inflight[pool.submit(_render_job, j)] = j
            fill()
            while inflight:
                finished, _ = wait(inflight, return_when=FIRST_COMPLETED)
                for f in finished:
                    j = inflight.pop(f)
                    try:
                        res = f.result()
                    except BrokenProcessPool:
                        broken = True
                        retry.append(j)
                        continue
                    on_done(res)
                fill()
        if not broken:
            return
        interrupt.halt_if_exiting()  # killed by Ctrl-C: no retry
        tries += 1
        if tries > retries:
            raise DatagenError(f"render workers kept dying; scenes {sorted(j['scene_id'] for j in retry)} (and any "
                               f"not started) not rendered after {retries} retries (out of memory? try fewer "
                               f"--workers)")
        log.warning("a render worker died; retrying %d unfinished scene(s) (attempt %d of %d)", len(retry),
                    tries, retries)


def _run_ray(jobs, address, max_scenes, on_done, retries=3):
    try:
        import ray
    except ImportError:
        raise DatagenError("--executor ray needs Ray: pip install 'ray[default]' (an optional extra: "
                           "pip install -e '.[ray]')") from None
    ray.init(address=address, ignore_reinit_error=True, log_to_driver=False,
             **({} if address else {"include_dashboard": False}))
    jobs = iter(jobs)
    first = next(jobs, None)
    if first is None:
        return
    gpu = first["device"] != "cpu"
    task = ray.remote(max_retries=retries, max_calls=max_scenes or 0, num_gpus=1 if gpu else 0)(_render_job)
    # tasks in flight: twice what the cluster runs at once, so memory stays flat however many scenes
    window = 2 * max(1, int(ray.cluster_resources().get("GPU" if gpu else "CPU", 1)))
    pending = itertools.chain([first], jobs)
    refs: list = []

    def fill():
        for j in itertools.islice(pending, max(0, window - len(refs))):
            refs.append(task.remote(dict(j, gpus=None)))  # Ray picks each task's GPU (CUDA_VISIBLE_DEVICES)
    with interrupt.on_interrupt(lambda: [ray.cancel(r, force=True) for r in refs]):
        fill()
        while refs:
            done, refs[:] = ray.wait(refs, num_returns=1)
            for d in done:
                on_done(ray.get(d))
            fill()


def dispatch(jobs, executor, workers, max_scenes, address, on_done) -> None:
    """Ctrl-C stops the render and its workers at once and removes the scenes they had in progress
    (under this run's lock every `.tmp_*` is this run's; Ray's cancelled tasks may still write)."""
    split_dirs: set[Path] = set()

    def noted(jobs):  # jobs are streamed: their split folders are noted as they pass
        for j in jobs:
            split_dirs.add(Path(j["split_dir"]))
            yield j

    def remove_temporaries():
        for t in (t for d in split_dirs for t in d.glob(".tmp_*")):
            shutil.rmtree(t, ignore_errors=True)
    with interrupt.hard(), interrupt.on_interrupt(remove_temporaries if executor == "local" else lambda: None):
        _dispatch_now(noted(jobs), executor, workers, max_scenes, address, on_done)


def _dispatch_now(jobs, executor, workers, max_scenes, address, on_done) -> None:
    if executor == "ray":
        _run_ray(jobs, address, max_scenes, on_done)
    elif workers > 1 or max_scenes:
        _run_local_pool(jobs, workers, max_scenes, on_done)
    else:
        try:
            for j in jobs:
                on_done(_render_job(j))
        finally:
            for r in _WORKER.values():
                r.bs.close()
            _WORKER.clear()
