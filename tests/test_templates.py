"""The trainers' Python files as templates (datagen/export/templates/): each is Python, and what an export
writes from them has every placeholder filled. No rendering: the exports are made of a few json files."""
from __future__ import annotations

import ast
import json
from pathlib import Path

import pytest

from datagen.export import snippets as S
from datagen.export import templating as TM
from datagen.export import zebrapose as ZP

TEMPLATES = {"gdrn_ref.py", "gdrn_dataset.py", "gdrnpp_config.py", "gdrnet_config.py", "zebrapose_info.py",
             "zebrapose_info_patch.py"}
TEXTS = {"gdrn_training.md", "zebrapose_training.md", "zebrapose_config.txt"}  # TRAINING.md, ZebraPose's config
CAM = {"fx": 300.5, "fy": 301.25, "cx": 160.0, "cy": 120.0, "width": 320, "height": 240, "depth_scale": 0.1}


def _export(root: Path, test_splits: tuple[str, ...]) -> dict[str, list[int]]:
    """What write_snippets reads of an export: models_info.json, scene_gt(_info).json, test targets."""
    def wj(p: Path, obj) -> None:
        p.parent.mkdir(parents=True, exist_ok=True)
        p.write_text(json.dumps(obj))
    wj(root / "models" / "models_info.json", {"1": {"diameter": 100.5, "symmetries_discrete": [[1]]},
                                              "2": {"diameter": 55.0}})
    (root / "models" / "obj_000001.png").write_bytes(b"")
    scene_ids = {}
    for split, n in [("train_pbr", 40), *((s, 1) for s in test_splits)]:
        insts = [(1, 700.0), (2, 900.0)] * n
        wj(root / split / "000000" / "scene_gt.json", {"0": [{"obj_id": o, "cam_t_m2c": [0, 0, z]} for o, z in insts]})
        wj(root / split / "000000" / "scene_gt_info.json", {"0": [{"visib_fract": 0.9} for _ in insts]})
        scene_ids[split] = [0]
    for s in test_splits:
        wj(root / ("test_targets_bop19.json" if s == "test" else f"{s}_targets_bop19.json"),
           [{"scene_id": 0, "im_id": 0, "obj_id": 1, "inst_count": 1}])
    return scene_ids


def _write_all(root: Path) -> list[Path]:
    """Every trainer's files for two exports (one test split; two, and so the optional lines), as written."""
    for trainer in ("gdrnet", "gdrnpp", "zebrapose"):
        for tests in (("test",), ("test", "test_marker")):
            d = root / f"{trainer}_{len(tests)}"
            scene_ids = _export(d, tests)
            S.write_snippets(d, trainer, "dgtpl", {1: "teabox", 2: "mug"}, scene_ids, CAM, 64)
    return [p for p in root.rglob("*") if p.is_file() and p.suffix in (".py", ".md", ".patch", ".txt")]


def _unfilled(files: list[Path]) -> list[str]:
    return [f"{p}: {ln.strip()}" for p in files for ln in p.read_text().splitlines() if S.PLACEHOLDER in ln]


def test_every_template_is_python_with_placeholders():
    assert set(S.template_names()) == TEMPLATES  # all of them ship beside snippets.py, and no stray one
    for name in TEMPLATES:
        text = S.template(name)
        ast.parse(text, filename=name)
        assert S.placeholders(text), name
        assert S.PLACEHOLDER not in S.fill(text, **{k: [] if kind == "line" else "x"
                                                    for k, kind in S.placeholders(text).items()})
    assert S.template("zebrapose_info_patch.py").splitlines()[-1] == ZP._ZP_INFO_LAST  # their file's last line


def test_the_texts_are_templates_too_and_every_placeholder_has_its_value(tmp_path):
    """TRAINING.md (both GDRN trainers, ZebraPose) and ZebraPose's config come from `gdrn_training.md`,
    `zebrapose_training.md` and `zebrapose_config.txt`, filled by the same `fill` (which refuses a missing or a
    leftover placeholder): each ships, names its values, and what is written has them all."""
    import importlib.resources
    shipped = {p.name for p in (importlib.resources.files(S.__package__) / "templates").iterdir()}
    assert shipped == TEMPLATES | TEXTS
    for name in TEXTS:
        assert len(S.placeholders(S.template(name))) >= 2, name
    files = _write_all(tmp_path)
    written = {p.name for p in files}
    assert {"TRAINING.md", "exp_dgtpl_BOP.txt", "exp_dgtpl_BOP_test_marker.txt"} <= written
    assert not _unfilled(files)


def test_fill_replaces_lines_and_tokens_and_refuses_what_does_not_match():
    text = 'NAME = "__DATAGEN_NAME__"\nfrom ref import __DATAGEN_NAME__ as _ref___DATAGEN_NAME__\nD = {\n' \
           '    # __DATAGEN_ROWS__\n}\nN = __DATAGEN_N__  # fps__DATAGEN_N___and_center\n'
    ast.parse(text)
    assert S.placeholders(text) == {"NAME": "inline", "ROWS": "line", "N": "inline"}
    assert S.fill(text, NAME="ds", ROWS=['    "a": 1,', '    "b": 2,'], N="64") == \
        'NAME = "ds"\nfrom ref import ds as _ref_ds\nD = {\n    "a": 1,\n    "b": 2,\n}\nN = 64  # fps64_and_center\n'
    assert S.fill(text, NAME="ds", ROWS=[], N="64").count("\n") == 5  # no lines: the placeholder line goes
    for bad in [dict(NAME="ds", ROWS=[]),  # missing
                dict(NAME="ds", ROWS=[], N="1", M="2"),  # unknown
                dict(NAME="ds", ROWS="    1,", N="1"),  # a line placeholder takes lines
                dict(NAME=["ds"], ROWS=[], N="1"),  # one inside a line takes a str
                dict(NAME="ds", ROWS=[], N=1),
                dict(NAME="__DATAGEN_N__", ROWS=[], N="1")]:  # a value that would leave a placeholder
        with pytest.raises(ValueError):
            S.fill(text, **bad)
    with pytest.raises(ValueError, match="malformed placeholder"):
        S.fill("x = __DATAGEN_lower__\n")
    with pytest.raises(ValueError, match="both as a line"):
        S.placeholders("# __DATAGEN_X__\nx = __DATAGEN_X__\n")


def test_written_files_have_every_placeholder_filled_and_parse(tmp_path, monkeypatch):
    used = []
    real = TM.template
    monkeypatch.setattr(TM, "template", lambda name: used.append(name) or real(name))
    files = _write_all(tmp_path)
    assert set(used) == TEMPLATES | TEXTS  # every template went into a written file
    names = {p.relative_to(tmp_path).as_posix() for p in files}
    assert {"gdrnet_2/gdrnet/ref_dgtpl.py", "gdrnpp_1/gdrnpp/dgtpl_datagen.py", "gdrnpp_2/gdrnpp/config_dgtpl.py",
            "zebrapose_1/zebrapose/common_dataset_info_dgtpl.py", "zebrapose_2/zebrapose/dgtpl.patch",
            "zebrapose_2/zebrapose/exp_dgtpl_BOP_test_marker.txt"} <= names
    assert _unfilled(files) == []
    for p in files:
        if p.suffix == ".py":
            ast.parse(p.read_text(), filename=str(p))
    patch = (tmp_path / "zebrapose_2" / "zebrapose" / "dgtpl.patch").read_text()
    hunk = patch.split("+++ b/zebrapose/tools_for_BOP/common_dataset_info.py\n")[1].split("\ndiff --git")[0]
    added = "\n".join([ln[1:] for ln in hunk.splitlines() if ln.startswith("+")][1:])  # after their last line
    ast.parse(added)  # the lines the patch appends to their common_dataset_info.py
    assert "dgtpl_obj_name_obj_id = {'teabox': 1, 'mug': 2}" in added


def test_the_unfilled_check_fails_on_a_template_written_as_it_is(tmp_path, monkeypatch):
    monkeypatch.setattr(TM, "fill", lambda text, **values: text)  # a writer that forgot to fill
    left = _unfilled(_write_all(tmp_path))
    assert any("ref_dgtpl.py: dataset_root = osp.join(bop_root, \"__DATAGEN_NAME__\")" in ln for ln in left)
    assert {Path(ln.split(":")[0]).name for ln in left} >= {"ref_dgtpl.py", "dgtpl_datagen.py", "config_dgtpl.py",
                                                            "common_dataset_info_dgtpl.py", "dgtpl.patch"}
