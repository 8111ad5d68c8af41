"""`datagen evaluate`: BOP results CSV against ground truth, per object and pooled.

Targets are the instances listed in `{split}_targets_bop19.json` (visib_fract >= 0.1), or, without
that file, every GT instance with visib_fract >= 0.1. Per image and object, estimates (best score
first) are matched to GT instances greedily by smallest ADD-(S); a target without an estimate
counts as a failure (infinite error).
"""
from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from ..bop.dataset import BopDataset, open_dataset
from ..bop.reader import label_pose
from ..errors import DatagenError
from ..fileio import check_size, read_json, write_bytes_atomic, write_json_atomic
from ..geometry import ROTATION_TOL, rotation_problem
from .metrics import (add, add_or_adds, adds, auc, is_symmetric, model_points, recall, rotation_error_deg,
                      symmetric_rotation_error_deg, symmetry_rotations, translation_error_mm)
from ..ply import read_ply

CSV_FIELDS = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
# The largest BOP test sets have ~10^4 targets, ~2 MB of results; 256 MiB holds about a million rows.
RESULTS_MAX_BYTES = 256 << 20
# Estimated rotations are written by other tools, often rounded to 4-6 decimals (~1e-4 off orthonormal),
# and an oracle's results repeat the benchmark's own labels (LM-O's up to 9.6e-3 off): the labels'
# tolerance passes both and refuses any matrix that is not a rotation (a 1 % scale is 2e-2 off).
RESULTS_ROTATION_TOL = ROTATION_TOL
# A translation farther than 10 km from the camera is no pose estimate (t = 1e308 overflowed the metrics).
RESULTS_MAX_T_MM = 1e7


def write_results_csv(path: Path, rows: list[dict]) -> None:
    lines = [",".join(CSV_FIELDS)]
    for r in rows:
        R = " ".join(f"{x:.8f}" for x in np.asarray(r["R"]).ravel())
        t = " ".join(f"{x:.6f}" for x in np.asarray(r["t"]).ravel())
        lines.append(f"{r['scene_id']},{r['im_id']},{r['obj_id']},{r['score']:.6f},{R},{t},{r.get('time', -1):.6f}")
    write_bytes_atomic(path, ("\n".join(lines) + "\n").encode())


def read_results_csv(path: str | Path, known_obj_ids: set[int] | None = None) -> list[dict]:
    path = Path(path)
    if not path.is_file():
        raise DatagenError(f"{path}: results file not found")
    check_size(path, RESULTS_MAX_BYTES, "BOP results CSV")
    rows = []
    with open(path, newline="", encoding="utf-8-sig") as f:  # a BOM (their merge_csv.py writes one) is not a header
        reader = csv.reader(f)
        header = next(reader, None)
        if header is None or [h.strip() for h in header] != CSV_FIELDS:
            raise DatagenError(f"{path}: line 1: the header must be '{','.join(CSV_FIELDS)}' (BOP results format)")
        for ln, row in enumerate(reader, start=2):
            if not row or all(not c.strip() for c in row):
                continue
            try:
                if len(row) != 7:
                    raise ValueError(f"{len(row)} fields instead of 7")
                R = np.array([float(x) for x in row[4].split()])
                t = np.array([float(x) for x in row[5].split()])
                if R.size != 9 or t.size != 3:
                    raise ValueError(f"R needs 9 numbers and t 3 (got {R.size} and {t.size})")
                if not (np.isfinite(R).all() and np.isfinite(t).all()):
                    raise ValueError("non-finite R or t")
                if np.abs(t).max() > RESULTS_MAX_T_MM:
                    raise ValueError(f"t {' '.join(f'{v:g}' for v in t)} is farther than {RESULTS_MAX_T_MM:g} mm (10 km) "
                                     f"from the camera; t is in millimetres, as BOP writes it")
                problem = rotation_problem(R, RESULTS_ROTATION_TOL)
                if problem:
                    raise ValueError(f"R {problem}; write the estimated rotation itself (9 numbers, row-major), "
                                     f"or orthonormalise it, e.g. with scipy's Rotation.from_matrix")
                rec = {"scene_id": int(row[0]), "im_id": int(row[1]), "obj_id": int(row[2]),
                       "score": float(row[3]), "R": R.reshape(3, 3), "t": t, "time": float(row[6])}
            except ValueError as e:
                raise DatagenError(f"{path}: line {ln}: malformed row ({e}): {','.join(row)[:120]}") from None
            if known_obj_ids is not None and rec["obj_id"] not in known_obj_ids:
                raise DatagenError(f"{path}: line {ln}: obj_id {rec['obj_id']} is not in the dataset's models_info.json "
                                   f"(known: {sorted(known_obj_ids)})")
            rows.append(rec)
    return rows


class GroundTruth:
    """Targets of a split with everything the metrics need (model points, diameters, symmetries)."""

    def __init__(self, dataset: str | Path | BopDataset, split: str = "test", n_points: int = 1000,
                 symmetric_override=None):
        ds = self.handle = open_dataset(dataset)  # a command's handle: its labels read once
        self.dataset, self.split = ds.root, split
        self.models_info = _models_info(self.dataset / "models" / "models_info.json", ds)
        self.symmetric = {o: is_symmetric(i) for o, i in self.models_info.items()}
        for o in symmetric_override or []:
            self.symmetric[int(o)] = True
        self.points = {o: model_points(read_ply(self.dataset / "models" / f"obj_{o:06d}.ply").trimesh(), n_points,
                                       seed=o) for o in self.models_info}
        targets = ds.targets(split)
        wanted = None
        if targets is not None:
            wanted = {(t["scene_id"], t["im_id"], t["obj_id"]) for t in targets}
        self._rotations: dict[int, np.ndarray] = {}
        self.instances = []  # (scene, im, obj, R, t)
        self.inst_index: list[int] = []  # each instance's index in its scene_gt.json list (mask files are named by it)
        self.images: set[tuple[int, int]] = set()
        for sd in ds.scenes(split):
            self._read_scene(sd, wanted)

    def rotations(self, obj: int) -> np.ndarray:
        """The object's symmetry rotations (continuous ones every degree), made once."""
        if obj not in self._rotations:
            self._rotations[obj] = symmetry_rotations(self.models_info[obj], n_continuous=360)
        return self._rotations[obj]

    def _read_scene(self, sd: Path, wanted: set | None) -> None:
        gfile, ifile = sd / "scene_gt.json", sd / "scene_gt_info.json"
        gt, info = self.handle.gt(sd), self.handle.gt_info(sd)
        if not isinstance(gt, dict) or not isinstance(info, dict):
            raise DatagenError(f"{gfile if not isinstance(gt, dict) else ifile}: must map image ids to lists of "
                               f"instances (BOP format); `datagen validate {self.dataset}` lists every problem")
        for k in sorted(gt, key=_image_key(gfile)):
            insts, infos = gt[k], info.get(k)
            if not isinstance(insts, list) or not isinstance(infos, list) or len(infos) != len(insts):
                raise DatagenError(f"{ifile}: image {k}: needs one entry per instance of {gfile} ({len(insts)}); "
                                   f"`datagen validate {self.dataset}` lists every problem")
            self.images.add((int(sd.name), int(k)))
            for n, (inst, inf) in enumerate(zip(insts, infos)):
                where = f"{gfile}: image {k} instance {n}"
                obj = inst.get("obj_id") if isinstance(inst, dict) else None
                if not isinstance(obj, int):
                    raise DatagenError(f"{where}: obj_id must be an integer (got {obj!r}); fix the label")
                if obj not in self.models_info:
                    raise DatagenError(f"{where}: obj_id {obj} has no model in {self.dataset / 'models'} "
                                       f"(models_info.json lists {sorted(self.models_info)}); add its "
                                       f"obj_{obj:06d}.ply and models_info.json entry, or evaluate against the "
                                       f"dataset these labels belong to")
                visib = inf.get("visib_fract") if isinstance(inf, dict) else None
                if not isinstance(visib, (int, float)) or not np.isfinite(visib):
                    raise DatagenError(f"{ifile}: image {k} instance {n}: visib_fract must be a number in 0..1 "
                                       f"(got {visib!r}); `datagen validate {self.dataset}` lists every problem")
                R, t = label_pose(inst, where)  # every label: a wrong one is wrong whether scored or not
                key = (int(sd.name), int(k), obj)
                if (wanted is not None and key not in wanted) or visib < 0.1:
                    continue
                self.instances.append((*key, R, t))
                self.inst_index.append(n)


def _models_info(path: Path, ds: BopDataset | None = None) -> dict[int, dict]:
    """models_info.json with the fields the metrics use, checked: obj_id keys and a positive diameter."""
    info = ds.models_info() if ds is not None else read_json(path)
    if not isinstance(info, dict):
        raise DatagenError(f"{path}: must map obj_ids to model entries (BOP format)")
    out = {}
    for k, v in info.items():
        d = v.get("diameter") if isinstance(v, dict) else None
        if not (k.isdigit() and isinstance(d, (int, float)) and np.isfinite(d) and d > 0):
            raise DatagenError(f"{path}: entry '{k}': needs an obj_id key and a positive 'diameter' (mm); "
                               f"`datagen validate {path.parent.parent}` lists every problem")
        out[int(k)] = v
    return out


def _image_key(file: Path):
    def key(k: str) -> int:
        if not (isinstance(k, str) and k.isdigit()):
            raise DatagenError(f"{file}: key '{k}' is not an image id (unpadded integer string, BOP format)")
        return int(k)
    return key


def check_images(gt: GroundTruth, results: list[dict], source: str) -> None:
    """Every result row must name an image of the split: a CSV made for another dataset or split is an
    error, not a page of misses."""
    images = gt.images
    for n, r in enumerate(results):
        if (r["scene_id"], r["im_id"]) not in images:
            raise DatagenError(f"{source}: row {n + 1} (scene_id {r['scene_id']}, im_id {r['im_id']}) is not an image of "
                               f"{gt.dataset / gt.split}; the results were made for another dataset or split: evaluate "
                               f"them against the dataset they were predicted on")


def evaluate(gt: GroundTruth, results: list[dict]) -> dict:
    by_key: dict[tuple, list[dict]] = {}
    for r in results:
        by_key.setdefault((r["scene_id"], r["im_id"], r["obj_id"]), []).append(r)
    groups: dict[tuple, list] = {}
    inst_of: dict[tuple, list] = {}
    for inst, n in zip(gt.instances, gt.inst_index):
        groups.setdefault(inst[:3], []).append(inst)
        inst_of.setdefault(inst[:3], []).append(n)
    per = []  # one record per target instance
    for key, insts in groups.items():
        ests = sorted(by_key.get(key, []), key=lambda r: -r["score"])
        obj = key[2]
        pts, sym = gt.points[obj], gt.symmetric[obj]
        free = list(range(len(insts)))
        matched = {}
        for e in ests:
            if not free:
                break
            errs = [add_or_adds(e["R"], e["t"], insts[i][3], insts[i][4], pts, sym) for i in free]
            j = free.pop(int(np.argmin(errs)))
            matched[j] = e
        for i, g in enumerate(insts):
            e = matched.get(i)
            key_i = {"scene_id": key[0], "im_id": key[1], "k": i, "inst": inst_of[key][i]}
            if e is None:
                per.append({"obj_id": obj, "add": np.inf, "adds": np.inf, "add_s": np.inf, "re": np.inf, "te": np.inf,
                            "re_sym": np.inf, "txy": np.inf, "tz": np.inf} | key_i)
                continue
            a = add(e["R"], e["t"], g[3], g[4], pts)
            s = adds(e["R"], e["t"], g[3], g[4], pts)
            d = np.asarray(e["t"], float).reshape(3) - np.asarray(g[4], float).reshape(3)
            per.append({"obj_id": obj, "add": a, "adds": s, "add_s": s if sym else a,
                        "re": rotation_error_deg(e["R"], g[3]), "te": translation_error_mm(e["t"], g[4]),
                        # by stage (datagen.pose.stages): rotation up to the symmetries, translation across the
                        # image and along the viewing axis (signed: > 0 estimated too far)
                        "re_sym": symmetric_rotation_error_deg(e["R"], g[3], gt.rotations(obj)),
                        "txy": float(np.hypot(d[0], d[1])), "tz": float(d[2])} | key_i)

    def table(rows):
        if not rows:
            return None
        diam = [gt.models_info[r["obj_id"]]["diameter"] for r in rows]
        found = [r for r in rows if np.isfinite(r["add"])]
        return {"instances": len(rows), "missing": len(rows) - len(found),
                "auc_adds": 100 * auc([r["adds"] for r in rows]), "auc_add_s": 100 * auc([r["add_s"] for r in rows]),
                "add_s": 100 * recall([r["add_s"] for r in rows], diam),
                "adds_recall": 100 * recall([r["adds"] for r in rows], diam),
                "add_recall": 100 * recall([r["add"] for r in rows], diam),
                "rot_err_deg": float(np.mean([r["re"] for r in found])) if found else None,
                "trans_err_mm": float(np.mean([r["te"] for r in found])) if found else None}
    objs = sorted({r["obj_id"] for r in per})

    def fin(x):
        return float(x) if np.isfinite(x) else None
    instances = [{"scene_id": r["scene_id"], "im_id": r["im_id"], "obj_id": r["obj_id"], "k": r["k"], "inst": r["inst"],
                  "diameter": float(gt.models_info[r["obj_id"]]["diameter"]), "add_s": fin(r["add_s"]),
                  "adds": fin(r["adds"]), "re": fin(r["re"]), "te": fin(r["te"]), "re_sym": fin(r["re_sym"]),
                  "txy": fin(r["txy"]), "tz": fin(r["tz"])} for r in per]
    return {"dataset": str(gt.dataset), "split": gt.split, "overall": table(per),
            "per_object": {str(o): table([r for r in per if r["obj_id"] == o]) for o in objs},
            "instances": instances}


def _f(x, nd=1):
    return "-" if x is None else f"{x:.{nd}f}"


def markdown(res: dict, title: str = "Evaluation") -> str:
    lines = [f"# {title}", "", f"{res['dataset']} ({res['split']})", "",
             "| object | instances | AUC ADD-S | AUC ADD-(S) | ADD-(S) | rot err (deg) | trans err (mm) |",
             "|---|---|---|---|---|---|---|"]
    rows = list(res["per_object"].items()) + [("all", res["overall"])]
    for name, t in rows:
        if t:
            lines.append(f"| {name} | {t['instances']} | {_f(t['auc_adds'])} | {_f(t['auc_add_s'])} | {_f(t['add_s'])} | "
                         f"{_f(t['rot_err_deg'], 2)} | {_f(t['trans_err_mm'], 2)} |")
    return "\n".join(lines) + "\n"


def evaluate_files(dataset, split, results_csv, out: Path | None = None, symmetric_override=None,
                   gt: GroundTruth | None = None) -> dict:
    """`dataset`: a folder or a BopDataset handle; `gt`: its GroundTruth, built once by a caller that scores
    several CSVs of one split."""
    gt = gt if gt is not None else GroundTruth(dataset, split, symmetric_override=symmetric_override)
    rows = read_results_csv(results_csv, set(gt.models_info))
    check_images(gt, rows, str(results_csv))
    res = evaluate(gt, rows)
    res["results"] = str(results_csv)
    if out is not None:
        out = Path(out)
        write_json_atomic(out.parent / f"{out.name}.json", res)  # names like noiseR2.5t4 hold dots
        write_bytes_atomic(out.parent / f"{out.name}.md", markdown(res).encode())
    return res
