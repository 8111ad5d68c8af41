"""The benchmarks: `bench` (speed and memory by stage) and `bench-pose` (the estimators' accuracy)."""
from __future__ import annotations

from pathlib import Path


from .args import EPOCHS, SEED, _command, _progress


def cmd_bench_pose(a) -> int:
    from ..pose.bench import run_pose_bench
    run_pose_bench(a.dataset, a.out, a.epochs, a.regress_epochs, a.seed, a.device, progress=not a.no_progress)
    print((Path(a.out) / "bench_pose.md").read_text())
    return 0


def _add_bench_pose(sub) -> None:
    bp = _command(sub, "bench-pose", "accuracy of the built-in estimators (gdr, regress, mean pose) on one variant",
                  "datagen bench-pose study/variants/I --out output/bench_pose --epochs 40", cmd_bench_pose)
    bp.add_argument("dataset", help="a BOP dataset with train_pbr/ and test/ (e.g. a study's variant I)")
    bp.add_argument("--out", required=True, help="report folder (runs, CSVs, bench_pose.md)")
    bp.add_argument("--epochs", type=EPOCHS, default=40, help="gdr training epochs")
    bp.add_argument("--regress-epochs", type=EPOCHS, help="regress training epochs (default: --epochs)")
    bp.add_argument("--seed", type=SEED, default=0, help="training seed")
    bp.add_argument("--device", default="auto", help="auto, cpu, cuda")
    _progress(bp)


def cmd_bench(a) -> int:
    from ..bench import run_bench
    run_bench(Path(a.dataset), Path(a.out), quick=a.quick)
    print((Path(a.out) / "bench.md").read_text())
    return 0


def _add_bench(sub) -> None:
    b = _command(sub, "bench", "per-stage speed on a rendered dataset (JSON + markdown)",
                 "datagen bench output/default --out output/bench --quick", cmd_bench)
    b.add_argument("dataset", nargs="?", default="output/default", help="a rendered dataset")
    b.add_argument("--out", default="output/bench", help="report folder")
    b.add_argument("--quick", action="store_true", help="skip the measurements that render")
