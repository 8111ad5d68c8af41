# The two set-up commands: `make render` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RECIPE ?= blender_scenes/default.yaml
OUT    ?= output/default

.PHONY: render test bench bench-pose objects remover clean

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

# The learned remover's default model (datagen/inpaint/weights/remover.pt, shipped): two renders of the
# tea box among distractors with seeds of their own (`make render` uses 0): default.yaml at 8 samples
# without its denoiser (seed 100, 8 scenes) and remover.yaml with OIDN and 3-8 random markers (seed 200,
# 4 scenes): 60 views, 120 twin pairs; then seeded training on one CPU thread (docs/removal.md).
REMOVER_RENDER      ?= output/remover_render
REMOVER_RENDER_OIDN ?= output/remover_render_oidn
REMOVER_STEPS       ?= 6000
remover: $(STAMP)
	$(BIN)/datagen render blender_scenes/default.yaml --out $(REMOVER_RENDER) --scenes 8 --samples 8 --seed 100 --denoiser none
	$(BIN)/datagen render blender_scenes/remover.yaml --out $(REMOVER_RENDER_OIDN) --scenes 4
	$(BIN)/datagen train-remover $(REMOVER_RENDER) $(REMOVER_RENDER_OIDN) --out datagen/inpaint/weights/remover.pt \
		--seed 0 --steps $(REMOVER_STEPS) --batch 16 --crop 64 --lr 1e-3 --threads 1

objects: $(STAMP)
	$(BIN)/datagen objects --out objects

clean:
	rm -rf $(VENV) output
