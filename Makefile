# The two commands of the README: `make run` (main job on the embedded default) and `make test`.
VENV := .venv
BIN := $(VENV)/bin
ROOT ?= data/dataset
VERSION ?= default
ARGS ?=
MODELS ?= models
REPORTS ?= reports
EPOCHS ?= 15
TRAIN_ARGS ?=
HOME_DIR ?= .actloc

.PHONY: setup run test test-fast lint format bench up down status clean

setup:
	@bash scripts/setup.sh

# Main job, the whole chain on the embedded default: build and publish a dataset version of procedural scenes through
# the build-dataset flow (local Prefect, 2 Dask workers; defaults in flows/build.py), train a small ActLoc on it,
# evaluate it against the baselines and print where the report is.
# Bigger: make run VERSION=big ARGS="--scenes 40 --waypoints 40" EPOCHS=40 TRAIN_ARGS="--size full"
run: setup
	$(BIN)/actloc build --root $(ROOT) --version $(VERSION) $(ARGS)
	$(BIN)/actloc dataset show --root $(ROOT) $(VERSION)
	$(BIN)/actloc train --root $(ROOT) --version $(VERSION) --registry $(MODELS) --epochs $(EPOCHS) $(TRAIN_ARGS)
	$(BIN)/actloc evaluate --root $(ROOT) --version $(VERSION) --registry $(MODELS) --model latest --out $(REPORTS)

# A local Prefect server + worker in the background, with the deployments of prefect.yaml; `make down` stops them.
up: setup
	$(BIN)/actloc server start --home $(HOME_DIR)

down:
	$(BIN)/actloc server stop --home $(HOME_DIR)

status:
	$(BIN)/actloc server status --home $(HOME_DIR)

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
	$(BIN)/python -m benchmarks.mapping
	$(BIN)/python -m benchmarks.build
	$(BIN)/python -m benchmarks.model
	$(BIN)/python -m benchmarks.evaluate

clean:
	rm -rf data/default data/dataset models reports
