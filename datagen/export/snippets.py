"""Registration code for the trainers, generated from the exported dataset (ids, names, scenes, camera).

None of the trainers takes a new dataset by name alone: GDR-Net/GDRNPP need a `ref/<name>.py`, a
dataset module imported by their `dataset_factory` and listed in its `_DSET_MOD_NAMES`, a config, and
entries in `lib/pysixd/dataset_params.py` and their test utilities; ZebraPose needs entries in
`common_dataset_info.py` and a config. For GDR-Net/GDRNPP all of it is one `NAME.patch` that `git apply`
takes in the trainer's checkout: new files plus lines inserted right above anchor lines of their files
(no leading context, so patches of several datagen datasets stack, and `git apply -R` takes them out
again, last applied first).
The dataset modules reuse the trainers' own PBR / BOP-test loaders (their classes hard-code
`ref.lm_full` / `ref.ycbv` / `ref.lmo_full`, so the subclasses point that name at our `ref` module
while the base code runs) and set the scene list, which the PBR loaders otherwise fix to 0..49.

`gdrn` writes GDR-Net's and GDRNPP's files, `zebrapose` ZebraPose's, from templates (`templating`); this
module picks them per trainer and writes them into the export.

The Python files the trainers run are templates in `templates/` beside this module (`gdrn_ref.py`,
`gdrn_dataset.py`, `gdrnpp_config.py`, `gdrnet_config.py`, `zebrapose_info.py`, `zebrapose_info_patch.py`):
their code as it is written into the export, with the export's values as `__DATAGEN_<NAME>__` placeholders
that `fill` replaces (see there). Open them to read or lint what a trainer gets. The texts are templates
there too, filled the same way: TRAINING.md (`gdrn_training.md`, `zebrapose_training.md`) and ZebraPose's
config (`zebrapose_config.txt`).
"""
from __future__ import annotations

from pathlib import Path

from ..bop.dataset import BopDataset, open_dataset
from ..fileio import write_bytes_atomic
from .gdrn import config_module, dataset_facts, dataset_module, gdrn_howto, patch_files, ref_module, trainer_patch
from .templating import PLACEHOLDER, fill, placeholders, template, template_names  # noqa: F401 (the API)
from .zebrapose import (ZEBRAPOSE_COMMIT, zebrapose_configs, zebrapose_facts, zebrapose_fixes_patch, zebrapose_howto,
                        zebrapose_info, zebrapose_patch)


def howto(trainer: str, name: str, scene_ids: dict, names: dict[int, str] | None = None, fps_count: int = 64,
          facts: dict | None = None) -> str:
    if trainer == "zebrapose":  # facts["zebrapose"]: zebrapose_facts(), set by write_snippets
        return zebrapose_howto(name, names or {}, facts["zebrapose"])
    return gdrn_howto(trainer, name, names or {}, scene_ids, facts or {"sym": []}, fps_count)


def write_snippets(dataset: Path | BopDataset, trainer: str, name: str, names: dict[int, str], scene_ids: dict,
                   cam: dict, fps_count: int) -> None:
    """The trainer's files, into the export `dataset` (a folder, or the handle the export has open on it)."""
    ds = open_dataset(dataset)
    root = ds.root
    facts = dataset_facts(ds, scene_ids, cam)
    if trainer == "zebrapose":
        facts["zebrapose"] = zebrapose_facts(ds, names, scene_ids, facts)
    files = {"TRAINING.md": howto(trainer, name, scene_ids, names, fps_count, facts)}
    if trainer in ("gdrnet", "gdrnpp"):
        files[f"{trainer}/ref_{name}.py"] = ref_module(root, name, names, scene_ids, cam, facts)
        files[f"{trainer}/{name}_datagen.py"] = dataset_module(trainer, name, scene_ids, cam)
        files[f"{trainer}/config_{name}.py"] = config_module(trainer, name, names, scene_ids, facts, fps_count)
        new_files = {dst: files[src] for src, dst in patch_files(trainer, name).items()}
        files[f"{trainer}/{name}.patch"] = trainer_patch(trainer, name, names, scene_ids, cam, facts, new_files)
    else:
        files[f"zebrapose/common_dataset_info_{name}.py"] = zebrapose_info(name, names, facts)
        for fname, cfg in zebrapose_configs(name, facts["zebrapose"]).items():
            files[f"zebrapose/{fname}"] = cfg
        files[f"zebrapose/{name}.patch"] = zebrapose_patch(name, names, facts["zebrapose"])
        files[f"zebrapose/zebrapose_{ZEBRAPOSE_COMMIT}_fixes.patch"] = zebrapose_fixes_patch()
    for rel, text in files.items():
        write_bytes_atomic(root / rel, text.encode())
