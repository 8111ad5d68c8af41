"""What a study is: its scales, the paper's figures it is read against, the noise grid and the checks of
its options, before any job runs."""
from __future__ import annotations

from pathlib import Path

from ..errors import DatagenError
from ..perturb import PAPER_GRID, noise_name
from ..variants import VARIANTS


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


def csv_name(dataset: str, seed: int, split: str) -> str:
    return f"datagenposeS{seed}_{dataset.replace('.', 'p').replace('-', '_')}-{split}.csv"  # BOP: METHOD_DATASET-SPLIT


def grid_points(sc: dict) -> list[tuple[float, float]]:
    if sc["grid"] == "full":
        return [(r, t) for r in PAPER_GRID["sigma_r"] for t in PAPER_GRID["sigma_t"]]
    return [(0.0, 0.0)] + THRESHOLD_GRID


def check_external(external: list[tuple[str, str, str]], sc: dict, noise: bool) -> None:
    """--external names a dataset of this study and a file, checked before the study starts, not after it."""
    names = list(VARIANTS) + ([noise_name(r, t) for r, t in grid_points(sc) if (r, t) != (0.0, 0.0)] if noise else [])
    for label, variant, csv in external:
        if variant not in names:
            raise DatagenError(f"--external {label}:{variant}={csv}: unknown variant '{variant}' "
                               f"(choose from {', '.join(names)})")
        if not Path(csv).is_file():
            raise DatagenError(f"--external {label}:{variant}={csv}: results file not found")


def check_removers(removers: list[str], own: str) -> list[str]:
    """`own`: the backend of the study's III (learned, or what an older study's III was made with)."""
    from ..inpaint.backends import BACKENDS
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
        from ..inpaint.learned import DEFAULT_MODEL, load_remover
        load_remover(DEFAULT_MODEL, "cpu")
    return removers


def check_reals(specs: list[str], reals: list[tuple[Path, str]]) -> None:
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
