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
	$(BIN)/python -m pytest -q

bench: $(STAMP)
	test -d $(OUT)/train_pbr || $(BIN)/datagen render $(RECIPE) --out $(OUT)
	$(BIN)/datagen bench $(OUT) --out output/bench

# the estimators' accuracy on the small study's variant I (render + variants ~20 min, training ~30 min)
bench-pose: $(STAMP)
	$(BIN)/datagen study $(RECIPE) --out output/study_small --scale small --prepare-only
	$(BIN)/datagen bench-pose output/study_small/variants/I --out output/bench_pose --epochs 180 --regress-epochs 300

# The learned remover's default model (datagen/inpaint/weights/remover.pt, shipped): the default recipe
# with its own seed (100; `make render` uses 0) at 8 samples (the twins share their noise, so more samples
# teach nothing more), 4 scenes x 5 views = 20 images, 40 twin pairs; then seeded training on the CPU.
REMOVER_RENDER ?= output/remover_render
REMOVER_STEPS  ?= 2000
remover: $(STAMP)
	test -d $(REMOVER_RENDER)/train_pbr || $(BIN)/datagen render blender_scenes/default.yaml --out $(REMOVER_RENDER) \
		--scenes 4 --samples 8 --seed 100
	$(BIN)/datagen train-remover $(REMOVER_RENDER) --out datagen/inpaint/weights/remover.pt --seed 0 \
		--steps $(REMOVER_STEPS) --batch 16 --crop 64 --lr 1e-3 --threads 1

objects: $(STAMP)
	$(BIN)/datagen objects --out objects

clean:
	rm -rf $(VENV) output
