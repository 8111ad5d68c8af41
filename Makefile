# The two set-up commands: `make render` and `make test`. Both create .venv on first use.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed
RECIPE ?= blender_scenes/default.yaml
OUT    ?= output/default

.PHONY: render test bench objects clean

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

objects: $(STAMP)
	$(BIN)/datagen objects --out objects

clean:
	rm -rf $(VENV) output
