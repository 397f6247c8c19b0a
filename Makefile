# The two commands of the README: `make run` (main job on the embedded default) and `make test`.
VENV := .venv
BIN := $(VENV)/bin
DATA ?= data/default
SEED ?= 0
POINTS ?= 32

.PHONY: setup run test test-fast lint format bench clean

setup:
	@bash scripts/setup.sh

# Main job (for now): generate the default procedural scene and build its SfM map, printing the summary.
run: setup
	$(BIN)/actloc scene generate --seed $(SEED) --out $(DATA)/scene.glb --json
	$(BIN)/actloc map build --scene $(DATA)/scene.glb --out $(DATA)/map --seed $(SEED) --points $(POINTS) --json

test: setup
	$(BIN)/python -m pytest -q

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

lint: setup
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

format: setup
	$(BIN)/ruff format . && $(BIN)/ruff check --fix .

bench: setup
	$(BIN)/python benchmarks/foundation.py

clean:
	rm -rf data/default
