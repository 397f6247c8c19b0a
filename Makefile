# The two commands of the README: `make run` (main job on the embedded default) and `make test`.
VENV := .venv
BIN := $(VENV)/bin
ROOT ?= data/dataset
VERSION ?= default
ARGS ?=
HOME_DIR ?= .actloc

.PHONY: setup run test test-fast lint format bench up down status clean

setup:
	@bash scripts/setup.sh

# Main job: build and publish a dataset version of the embedded procedural scenes through the build-dataset flow
# (local Prefect, 2 Dask workers; defaults in flows/build.py), then show it.
# Bigger: make run VERSION=big ARGS="--scenes 40 --rooms 4 --mapping-points 32 --waypoints 40"
run: setup
	$(BIN)/actloc build --root $(ROOT) --version $(VERSION) $(ARGS)
	$(BIN)/actloc dataset show --root $(ROOT) $(VERSION)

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
	$(BIN)/python -m benchmarks.build
	$(BIN)/python -m benchmarks.model

clean:
	rm -rf data/default data/dataset
