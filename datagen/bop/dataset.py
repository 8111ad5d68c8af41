"""One handle on a BOP dataset for the length of a command: each split listed once, each label file read once.

Why: `datagen variants` validates the render, makes its masks, inpaints it and writes five variants, and
each of those stages used to find the dataset again: list the scenes of a split (on the tiny render,
nine times for train_pbr), read the same label files (each scene_gt.json up to nine times, validation's
read included) and walk the same image folders for its input fingerprints (once per variant). A stage
now takes a `BopDataset`, or a path that it opens into one (`open_dataset`), and passes it on, so the
first stage that needs a thing reads it and every later stage gets the same answer.

What a handle keeps, and why that is safe: the scene folders of each split, the label files (`LABELS`),
the dataset's own files (`DATASET_FILES`: camera.json, models_info.json, names.json, a split's targets)
and the fingerprints of what `datagen render` or `datagen capture` wrote (`RENDER_OUTPUTS`). No stage
after those writes any of them into the dataset (masks write mask_<variant>_*, inpainting a folder that
may not be named like an input, variants and perturb a new dataset), so within one command they cannot
change under the handle. Stage records (masks.json, inpaint.json, .NAME.datagen.json) are written while
a command runs: they are not kept here but by `fileio.record_scope` (read once while unchanged). A
handle is for one command; nothing is read when it is opened, so every error comes, with its message,
from the step that needs the file, as before.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import DatagenError
from ..fileio import read_json
from ..guard import fingerprint, fingerprint_part
from .reader import list_scenes, list_splits

# scene_gt_noise.json: `datagen perturb`'s record of the noise in a perturbed dataset's labels
LABELS = ("scene_gt.json", "scene_camera.json", "scene_gt_info.json", "scene_markers.json", "scene_gt_noise.json")
# folders and files only the render (or a capture) writes: their fingerprints are taken once per handle
RENDER_OUTPUTS = frozenset({"rgb", "rgb_marker", "rgb_markeraug", "depth", "depth_marker", "depth_markeraug",
                            "mask", "mask_visib", "models", *LABELS})
DEPTHS = ("exact", "sensor")
# dataset-level files, relative to the root, that only the writer of a dataset writes: read once per handle
DATASET_FILES = ("camera.json", "models/models_info.json", "models/names.json")
TARGETS_SUFFIX = "_targets_bop19.json"


def _dataset_file(rel: str) -> bool:
    return rel in DATASET_FILES or (rel.endswith(TARGETS_SUFFIX) and "/" not in rel)


def image_folder(scene_dir: Path, variant: str) -> str:
    """The images that carry the markers: our twin folder, or plain rgb/ for a user's capture."""
    return f"rgb_{variant}" if (scene_dir / f"rgb_{variant}").is_dir() else "rgb"


def depth_folder(scene_dir: Path, variant: str, depth: str = "exact") -> str:
    """The depth the visibility test reads: the twin's exact depth (or plain depth/ for a user's capture),
    or with `depth` "sensor" the depth sensor's (`sensor.depth` of the render), as a real capture has."""
    if depth == "sensor":
        return f"depth_sensor_{variant}"
    return f"depth_{variant}" if (scene_dir / f"depth_{variant}").is_dir() else "depth"


def mask_folders(variant: str, dilations: list[int]) -> list[str]:
    """The marker mask folders `datagen masks` writes per scene: M0 (`_proj`), then one per dilation."""
    return [f"mask_{variant}_proj"] + [f"mask_{variant}_d{n}" for n in dilations]


@dataclass(eq=False)
class BopDataset:
    """A BOP dataset opened once: its root, the scene folders of each split (listed on first use), each
    scene's labels (read on first use) and the fingerprints of its rendered folders. Scene folders are
    plain paths (root/split/NNNNNN), as every stage and worker process already takes them."""
    root: Path
    _splits: list[str] | None = field(default=None, init=False, repr=False)
    _scenes: dict[str, list[Path]] = field(default_factory=dict, init=False, repr=False)
    _labels: dict[Path, Any] = field(default_factory=dict, init=False, repr=False)
    _parts: dict[Path, bytes] = field(default_factory=dict, init=False, repr=False)
    _files: dict[str, Any] = field(default_factory=dict, init=False, repr=False)

    def check_root(self) -> None:
        """The dataset folder exists (masks and inpaint refuse a missing one with this message)."""
        if not self.root.is_dir():
            raise DatagenError(f"{self.root}: dataset folder not found")

    def has_split(self, split: str) -> bool:
        return (self.root / split).is_dir()

    def scenes(self, split: str) -> list[Path]:
        """The scene folders of a split, sorted (listed once; a missing split is `list_scenes`' error)."""
        if split not in self._scenes:
            self._scenes[split] = list_scenes(self.root / split)
        return list(self._scenes[split])

    def require_folders(self, split: str, folders: tuple[str, ...], why: str) -> list[Path]:
        """The scenes of a split, each checked to hold `folders` (`{folder}: missing; {why}` otherwise)."""
        scenes = self.scenes(split)
        for sd in scenes:
            for d in folders:
                if not (sd / d).is_dir():
                    raise DatagenError(f"{sd / d}: missing; {why}")
        return scenes

    @property
    def splits(self) -> list[str]:
        """The dataset's splits (`list_splits`: folders whose scene folders hold BOP labels), listed once."""
        if self._splits is None:
            self._splits = list_splits(self.root)
        return list(self._splits)

    def labels(self, scene_dir: Path, name: str) -> Any:
        """A scene's label file (one of LABELS), read once; `read_json`'s errors name the file. Callers
        share the parsed object and must not change it."""
        if name not in LABELS:
            raise ValueError(f"{name}: not a label file {LABELS}")
        path = Path(scene_dir) / name
        if path not in self._labels:
            self._labels[path] = read_json(path)
        return self._labels[path]

    def gt(self, scene_dir: Path) -> dict:
        return self.labels(scene_dir, "scene_gt.json")

    def camera(self, scene_dir: Path) -> dict:
        return self.labels(scene_dir, "scene_camera.json")

    def gt_info(self, scene_dir: Path) -> dict:
        return self.labels(scene_dir, "scene_gt_info.json")

    def markers(self, scene_dir: Path) -> dict:
        return self.labels(scene_dir, "scene_markers.json")

    def noise(self, scene_dir: Path) -> dict | None:
        """`datagen perturb`'s noise record of a scene's labels, or None where its labels are not perturbed."""
        return self.labels(scene_dir, "scene_gt_noise.json") if (Path(scene_dir) / "scene_gt_noise.json").is_file() \
            else None

    def image_ids(self, scene_dir: Path) -> list[int]:
        """The image ids of a scene, as scene_gt.json lists them, sorted."""
        return sorted(int(k) for k in self.gt(scene_dir))

    def file(self, rel: str, what: str = "") -> Any:
        """A dataset-level file (one of DATASET_FILES, or SPLIT_targets_bop19.json), read once; `read_json`'s
        errors (`what`: for its message). Callers share the parsed object and must not change it."""
        if not _dataset_file(rel):
            raise ValueError(f"{rel}: not a dataset file {DATASET_FILES}")
        if rel not in self._files:
            self._files[rel] = read_json(self.root / rel, what)
        return self._files[rel]

    def has_file(self, rel: str) -> bool:
        return rel in self._files or (self.root / rel).is_file()

    def models_info(self) -> dict:
        return self.file("models/models_info.json")

    def targets(self, split: str) -> list | None:
        """The split's BOP19 targets (SPLIT_targets_bop19.json), or None where the split has none."""
        rel = f"{split}{TARGETS_SUFFIX}"
        return self.file(rel) if self.has_file(rel) else None

    def parsed(self, path: Path) -> tuple[bool, Any]:
        """(True, the parse) of a label or dataset file this handle has read or been given, else (False, None):
        validation takes what an earlier step parsed rather than reading the file again."""
        path = Path(path)
        if path in self._labels:
            return True, self._labels[path]
        rel = self._rel(path)
        return (True, self._files[rel]) if rel in self._files else (False, None)

    def _rel(self, path: Path) -> str | None:
        if path.parent not in (self.root, self.root / "models"):
            return None
        rel = path.relative_to(self.root).as_posix()
        return rel if _dataset_file(rel) else None

    def known(self, path: Path, parsed: Any) -> None:
        """A label or dataset file another reader has parsed already (`datagen validate`'s walk over the
        dataset reads every one), or a writer has just written: later steps take it from here instead of
        reading it again."""
        path = Path(path)
        if path.name in LABELS:
            self._labels.setdefault(path, parsed)
        elif self._rel(path) is not None:
            self._files.setdefault(self._rel(path), parsed)

    def fingerprint(self, *paths: Path) -> str:
        """`guard.fingerprint` of paths (the same digest), each of RENDER_OUTPUTS walked once per handle."""
        return fingerprint(*paths, part=self._part)

    def _part(self, p: Path) -> bytes:
        if p.name not in RENDER_OUTPUTS or self.root not in p.parents:
            return fingerprint_part(p)
        if p not in self._parts:
            self._parts[p] = fingerprint_part(p)
        return self._parts[p]


def open_dataset(dataset: str | Path | BopDataset) -> BopDataset:
    """The handle of a dataset: `dataset` itself when it is one, else a new one on that folder. Opening
    reads nothing; each check runs, with its own message, where a stage first needs the thing it checks."""
    return dataset if isinstance(dataset, BopDataset) else BopDataset(Path(dataset))
