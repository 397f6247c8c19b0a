# The two commands of the README: `make run` (main job on the embedded default) and `make test`.
VENV := .venv
BIN := $(VENV)/bin
DATA ?= data/default
SEED ?= 0
POINTS ?= 32
WAYPOINTS ?= 12

.PHONY: setup run test test-fast lint format bench clean

setup:
	@bash scripts/setup.sh

# Main job (for now): generate the default procedural scene, build its SfM map and label waypoints, printing the summaries.
run: setup
	$(BIN)/actloc scene generate --seed $(SEED) --out $(DATA)/scene.glb --json
	$(BIN)/actloc map build --scene $(DATA)/scene.glb --out $(DATA)/map --seed $(SEED) --points $(POINTS) --json
	$(BIN)/actloc label --scene $(DATA)/scene.glb --map $(DATA)/map --out $(DATA)/labels --waypoints $(WAYPOINTS) --seed $(SEED) --json

test: setup
	$(BIN)/python -m pytest -q

test-fast: setup
	$(BIN)/python -m pytest -q -m "not slow"

lint: setup
	$(BIN)/ruff check . && $(BIN)/ruff format --check .

format: setup
	$(BIN)/ruff format . && $(BIN)/ruff check --fix .

bench: setup
	$(BIN)/python -m benchmarks.foundation
	$(BIN)/python -m benchmarks.labels

clean:
	rm -rf data/default
