# The two set-up commands: `make render` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RECIPE ?= blender_scenes/default.yaml
OUT    ?= output/default

.PHONY: render test bench bench-pose objects remover remover-data remover-heldout clean

$(STAMP): pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --disable-pip-version-check -e '.[test]'
	touch $(STAMP)

render: $(STAMP)
	$(BIN)/datagen render $(RECIPE) --out $(OUT)

test: $(STAMP)
	$(BIN)/python -m pytest -q --durations=25

bench: $(STAMP)
	test -d $(OUT)/train_pbr || $(BIN)/datagen render $(RECIPE) --out $(OUT)
	$(BIN)/datagen bench $(OUT) --out output/bench

# the estimators' accuracy on the small study's variant I (render + variants ~20 min, training ~30 min)
bench-pose: $(STAMP)
	$(BIN)/datagen study $(RECIPE) --out output/study_small --scale small --prepare-only
	$(BIN)/datagen bench-pose output/study_small/variants/I --out output/bench_pose --epochs 180 --regress-epochs 300

# The learned remover's default model (datagen/inpaint/weights/remover.pt, shipped), from twin pairs of
# five renders with seeds of their own (`make render` uses 0), 80 views at 640x480 (docs/removal.md,
# "Building the default model"): default.yaml at 8 samples without its denoiser; remover.yaml (OIDN,
# 3-8 random markers on two targets); remover_randomised.yaml (randomised rooms, 16 samples, no
# denoiser, 9 mm markers); remover_camera.yaml (HDRI skies, the realistic colour camera with JPEG,
# 4 mm markers seen in reflections); remover_large.yaml (five targets, lamps only, 12 mm markers). Then
# seeded training on one CPU thread, its crops drawn ahead by a worker process on another core
# (--workers auto; the same weights as without one).
REMOVER_DATA   ?= output/remover
REMOVER_STEPS  ?= 8000
REMOVER_RENDERS = $(REMOVER_DATA)/default $(REMOVER_DATA)/remover $(REMOVER_DATA)/randomised $(REMOVER_DATA)/camera \
                  $(REMOVER_DATA)/large
remover-data: $(STAMP)
	$(BIN)/datagen render blender_scenes/default.yaml --out $(REMOVER_DATA)/default --scenes 4 --samples 8 --seed 100 \
		--denoiser none --no-progress
	$(BIN)/datagen render blender_scenes/remover.yaml --out $(REMOVER_DATA)/remover --no-progress
	$(BIN)/datagen render blender_scenes/remover_randomised.yaml --out $(REMOVER_DATA)/randomised --no-progress
	$(BIN)/datagen render blender_scenes/remover_camera.yaml --out $(REMOVER_DATA)/camera --no-progress
	$(BIN)/datagen render blender_scenes/remover_large.yaml --out $(REMOVER_DATA)/large --no-progress
remover: remover-data
	$(BIN)/datagen train-remover $(REMOVER_RENDERS) --out datagen/inpaint/weights/remover.pt \
		--seed 0 --steps $(REMOVER_STEPS) --batch 16 --crop 64 --lr 1e-3 --threads 1

# The remover's held-out measurement (docs/removal.md, "Held-out renders"): objects, recipe, camera and
# seed of no training render; about 30 min on 2 cores
REMOVER_HELDOUT ?= output/remover_heldout
remover-heldout: $(STAMP)
	$(BIN)/datagen objects --unseen --out output/unseen
	$(BIN)/datagen render blender_scenes/bop_pbr.yaml --bop-dataset output/unseen --out $(REMOVER_HELDOUT) \
		--scenes 5 --views 5 --seed 11 --no-progress
	$(BIN)/datagen masks $(REMOVER_HELDOUT) --no-progress
	$(BIN)/datagen masks $(REMOVER_HELDOUT) --variant markeraug --no-progress
	for v in marker markeraug; do $(BIN)/datagen fidelity $(REMOVER_HELDOUT) --variant $$v \
		--out $(REMOVER_HELDOUT)_fidelity_$$v --backends telea,fsr,learned || exit 1; done

objects: $(STAMP)
	$(BIN)/datagen objects --out objects

clean:
	rm -rf $(VENV) output
