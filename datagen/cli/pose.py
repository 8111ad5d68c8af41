"""The pose commands: `train`, `predict`, `evaluate`, `real-test` and `study`."""
from __future__ import annotations

from pathlib import Path

from ..errors import DatagenError
from ..guard import MAX_IDS, float_in, int_in
from .args import EPOCHS, SEED, _command, _progress


def cmd_train(a) -> int:
    from ..pose.train import train
    rec = train(a.dataset, a.out, a.epochs, a.seed, a.device, a.batch, a.lr, a.init, progress=not a.no_progress,
                estimator=a.estimator, coords_cache=a.coords_cache, ema=a.ema, encoder=a.encoder,
                augment=a.augment, min_visib=a.min_visib, split=a.split)
    print(f"trained on {rec['instances']} instances, {len(rec['loss_history'])} epochs, final loss "
          f"{rec['loss_history'][-1]:.4f} ({rec['seconds']:.1f} s on {rec['device']}) -> {a.out}/model.pt")
    return 0


def _add_train(sub) -> None:
    tr = _command(sub, "train", "train the compact RGB pose estimator on a BOP dataset",
                  "datagen train output/variants/I --out runs/I --epochs 150", cmd_train)
    tr.add_argument("dataset", help="a BOP dataset with train_pbr/")
    tr.add_argument("--out", required=True, help="run folder (checkpoints, model.pt, run.json)")
    tr.add_argument("--split", default="train_pbr", help="the split to train on (e.g. tune: the part of a real split "
                    "`datagen real-split` cuts for fine-tuning)")
    tr.add_argument("--epochs", type=EPOCHS, default=30, help="training epochs")
    tr.add_argument("--seed", type=SEED, default=0, help="training seed")
    tr.add_argument("--device", default="auto", help="auto (GPU when present), cpu, cuda")
    tr.add_argument("--batch", type=int_in(2, 4096, " crops (batch norm needs two)"), default=32, help="batch size")
    tr.add_argument("--lr", type=float_in(0, 1, " (AdamW learning rate)", low_open=True), default=1e-3,
                    help="learning rate")
    tr.add_argument("--ema", type=float_in(0, 1, " (a fraction of the run's steps)"), default=0.0,
                    help="model.pt is the moving average of the weights over this last fraction of the optimiser "
                         "steps; 0: the last weights (docs/pose-and-study.md has what the average measured)")
    tr.add_argument("--init", help="start from this run's weights (fine-tuning)")
    tr.add_argument("--estimator", default="gdr", choices=["gdr", "regress"],
                    help="gdr: dense coordinates + mask, then PnP (GDR-Net family); regress: direct pose regression")
    tr.add_argument("--encoder", default="scratch", choices=["scratch", "lite0"],
                    help="gdr's image encoder: scratch (trained from nothing on the 64 px crop) or lite0 "
                         "(EfficientNet-Lite0 with its ImageNet weights, on a 128 px crop; shipped in a wheel)")
    tr.add_argument("--augment", default=None, choices=["basic", "sim2real"],
                    help="appearance augmentation of the training crops: basic (mild colour, blur, noise, dropout) "
                         "or sim2real (GDRNPP's strong colour list and backgrounds replaced by real photographs; gdr "
                         "only); default sim2real for gdr, basic for regress (docs/pose-and-study.md has "
                         "what each measured on real photos)")
    tr.add_argument("--min-visib", type=float_in(0, 1, " (a visible fraction)"), default=0.1,
                    help="instances less visible than this fraction are not trained on")
    tr.add_argument("--coords-cache", help="folder for gdr's ray-cast coordinate targets, shareable between "
                    "variants with the same labels (default RUN/coords)")
    _progress(tr)


def cmd_predict(a) -> int:
    from ..pose.predict import predict
    n = predict(a.run, a.dataset, a.out, a.split, a.device, a.baseline, solver=a.solver,
                tta=False if a.no_tta else None)
    print(f"{n} poses -> {a.out}")
    return 0


def _add_predict(sub) -> None:
    pr = _command(sub, "predict", "poses for a split's targets as a BOP results CSV",
                  "datagen predict runs/I --dataset output/variants/I --split test --out results/I.csv", cmd_predict)
    pr.add_argument("run", help="a finished `datagen train` run folder")
    pr.add_argument("--dataset", required=True, help="BOP dataset to predict on")
    pr.add_argument("--split", default="test", help="split folder")
    pr.add_argument("--out", required=True, help="results CSV")
    pr.add_argument("--device", default="auto", help="auto, cpu, cuda")
    pr.add_argument("--baseline", choices=["mean"], help="mean: the training set's mean pose (a floor)")
    pr.add_argument("--solver", choices=["ransac", "head", "hybrid"],
                    help="gdr runs: pose from the maps by RANSAC-PnP, the learned Patch-PnP head, or PnP rotation "
                         "with the head's translation (default: the measured best, see docs/pose-and-study.md)")
    pr.add_argument("--no-tta", action="store_true",
                    help="gdr runs: one crop per box (default: the head's pose averaged over 9 shifted/scaled crops)")


def cmd_evaluate(a) -> int:
    from ..pose.evaluate import evaluate_files, markdown
    res = evaluate_files(a.dataset, a.split, a.results, Path(a.out) if a.out else None, a.symmetric)
    print(markdown(res, f"Evaluation of {a.results}"))
    return 0


def _add_evaluate(sub) -> None:
    ev = _command(sub, "evaluate", "ADD / ADD-S / ADD-(S) / AUC of a BOP results CSV",
                  "datagen evaluate --dataset output/variants/I --split test --results results/I.csv", cmd_evaluate)
    ev.add_argument("--dataset", required=True, help="BOP dataset with the ground truth")
    ev.add_argument("--split", default="test", help="split folder")
    ev.add_argument("--results", required=True, help="BOP results CSV (ours, GDR-Net's, ZebraPose's)")
    ev.add_argument("--out", help="write OUT.json and OUT.md")
    ev.add_argument("--symmetric", type=int_in(0, MAX_IDS - 1, " (an obj_id)"), action="append",
                    help="treat this obj_id as symmetric (override)")


def cmd_real_test(a) -> int:
    from ..pose.realcompare import parse_runs, run_real_test
    s = run_real_test(parse_runs(a.run), a.real, a.out, a.device, floor=not a.no_floor, renders=a.renders)
    print((Path(a.out) / "real_test.md").read_text())
    print(f"{s['instances']} instances of {s['images']} real images -> {Path(a.out) / 'real_test.json'}")
    return 0


def _add_real_test(sub) -> None:
    rt = _command(sub, "real-test", "trained runs side by side on a real BOP test split: per-object ADD-(S) and AUCs, "
                  "the mean-pose floor, paired CIs",
                  "datagen real-test --real /data/lmo:test --run realistic=runs/realistic --run randomised=runs/randomised "
                  "--out output/real_lmo", cmd_real_test)
    rt.add_argument("--real", required=True, metavar="DIR[:SPLIT]", help="a real BOP dataset (models/, the split with "
                    "rgb/, scene_gt.json, scene_camera.json, scene_gt_info.json; no depth needed); SPLIT defaults to test")
    rt.add_argument("--run", action="append", required=True, metavar="LABEL=RUN",
                    help="a finished `datagen train` run; repeat for other training sets (the same label again: "
                         "another seed of that training set)")
    rt.add_argument("--out", required=True, help="folder for view/, results/, real_test.json and real_test.md")
    rt.add_argument("--device", default="auto", help="auto, cpu, cuda")
    rt.add_argument("--no-floor", action="store_true", help="leave out the first run's training mean pose")
    rt.add_argument("--renders", metavar="DIR[:SPLIT]",
                    help="held-out renders of the same objects (a BOP dataset with labels and mask_visib) whose errors "
                         "by stage stand beside the real split's; default: the first run's training dataset's test "
                         "split, where it has one")


def cmd_real_split(a) -> int:
    from ..pose.realsplit import real_split
    s = real_split(a.real, a.out, a.block, a.gap)
    for part, n in s.items():
        print(f"{part}: {n['images']} images, {n['instances']} instances -> {Path(a.out) / part}")
    return 0


def _add_real_split(sub) -> None:
    rs = _command(sub, "real-split", "cut a real BOP split into a part to fine-tune on and a part to test on (blocks of "
                  "frames in turn, never neighbours), with masks ray-cast from the annotated objects",
                  "datagen real-split --real /data/lmo:test --out output/lmo_split", cmd_real_split)
    rs.add_argument("--real", required=True, metavar="DIR[:SPLIT]", help="a real BOP dataset (models/, the split with "
                    "rgb/, scene_gt.json, scene_camera.json, scene_gt_info.json); SPLIT defaults to test")
    rs.add_argument("--out", required=True, help="the new dataset: models/, tune/ and eval/")
    rs.add_argument("--block", type=int_in(1, 100000, " frames"), default=10,
                    help="consecutive frames per block; blocks go to tune and eval in turn")
    rs.add_argument("--gap", type=int_in(0, 100000, " frames"), default=2,
                    help="frames left out at the start of every block after the first, so no eval frame neighbours "
                         "a training one")


def cmd_study(a) -> int:
    from ..study import run_study
    external = []
    for spec in a.external or []:
        head, sep, csv = spec.partition("=")
        label, sep2, variant = head.partition(":")
        if not (sep and sep2 and label and variant and csv):
            raise DatagenError(f"--external '{spec}': write TRAINER:VARIANT=RESULTS.csv, e.g. gdrnet:III=gdrn_III-test.csv")
        external.append((label, variant, csv))
    res = run_study(a.recipe, a.out, a.scale, a.seeds, a.device, progress=not a.no_progress, external=external,
                    estimator=a.estimator, prepare_only=a.prepare_only, twins=a.twins, jobs=a.jobs,
                    real_tests=a.real_test, removers=a.compare_remover, augment=a.augment)
    if a.prepare_only:  # no report: the datasets are the result
        for name, path in res["datasets"].items():
            print(f"{name}: {path}")
        return 0
    print((Path(a.out) / "report.md").read_text())
    print(f"report: {Path(a.out) / 'report.md'}")
    return 0


def _add_study(sub) -> None:
    st = _command(sub, "study", "the whole marker study: render, variants, noise, train, evaluate, report",
                  "datagen study blender_scenes/default.yaml --out study --scale small", cmd_study)
    st.add_argument("recipe", help="recipe YAML")
    st.add_argument("--out", required=True, help="study folder (render/, variants/, runs/, report.md)")
    st.add_argument("--scale", default="tiny", help="tiny (tests, minutes), small (a CPU afternoon), medium (small's "
                                                    "data with 5 seeds: a CPU night; grows a small study in place), "
                                                    "paper (GPU)")
    st.add_argument("--seeds", type=int, help="training seeds per dataset (default: tiny 1, small 3, medium 5, paper 3)")
    st.add_argument("--estimator", default="gdr", choices=["gdr", "regress"], help="the built-in estimator to train")
    st.add_argument("--augment", default="basic", choices=["basic", "sim2real"],
                    help="the training crops' augmentation (see `datagen train --augment`); basic, with which the "
                         "study's figures were measured; sim2real measured better on real photos (gdr only)")
    st.add_argument("--prepare-only", action="store_true",
                    help="render, build the variants and the noise grid, then stop (no training)")
    st.add_argument("--device", default="auto", help="auto, cpu, cuda (rendering and training), or a Cycles GPU "
                    "type (optix, hip, oneapi, metal) for rendering with training on auto")
    st.add_argument("--twins", choices=["influence", "full"], help="marker twins rendered only where their markers "
                   "can change the image, or in full (default: render.twins, influence)")
    st.add_argument("--jobs", type=int, help="models trained at once, each with cores / jobs threads (default: 2 "
                    "on a CPU with 2 or more cores, 1 on a GPU)")
    st.add_argument("--real-test", action="append", metavar="DIR[:SPLIT]",
                    help="also test every model of I-V on a real BOP test split (e.g. YCB-V's test; objects matched "
                         "by names.json or geometry, boxes from its scene_gt_info); repeatable; SPLIT defaults to test")
    st.add_argument("--compare-remover", action="append", metavar="BACKEND",
                    help="also build III with this inpainting backend (e.g. fsr; III itself is learned) as III-BACKEND, train on it and "
                         "compare it with III and I (paired CIs); repeatable")
    st.add_argument("--external", action="append", metavar="TRAINER:VARIANT=CSV",
                    help="an external trainer's BOP results CSV on the markerless test split, reported beside ours")
    _progress(st)
