# The two commands of the README: `make run` (main job on the embedded default) and `make test`.
VENV := .venv
BIN := $(VENV)/bin
# Named defaults (root, scenes, waypoints, epochs, ...): flows/presets.py
PRESET ?= default
VERSION ?= $(PRESET)
ARGS ?=
TRAIN_ARGS ?=
HOME_DIR ?= .actloc

.PHONY: setup run benchmark sealed catalog curve recipes planning test test-fast lint format bench up down status clean

setup:
	@bash scripts/setup.sh

# Main job, the whole chain on the embedded default: build and publish a dataset version of procedural scenes through
# the build-dataset flow (local Prefect, 2 Dask workers), train a small ActLoc on it, evaluate it against the
# baselines and print where the report is. Every default is the preset's (flows/presets.py).
# Bigger: make run VERSION=big ARGS="--scenes 40 --waypoints 40" TRAIN_ARGS="--epochs 40 --size full"
run: setup
	$(BIN)/actloc build --preset $(PRESET) --version $(VERSION) $(ARGS)
	$(BIN)/actloc dataset show --preset $(PRESET) $(VERSION)
	$(BIN)/actloc train --preset $(PRESET) --version $(VERSION) --resume $(TRAIN_ARGS)
	$(BIN)/actloc evaluate --preset $(PRESET) --version $(VERSION) --model latest,pretrained

# The benchmark (the protocol: docs/protocol.md). ActLoc, LWL and gbdt train on the catalog generator's homes (make
# catalog, preset catalog) and are scored once on the sealed test split (make sealed): the procedural benchmark's 6
# sealed homes (preset benchmark, version heldout: its 10 val and 6 test homes) and the catalog track's 6 (preset
# catalog-heldout), with Sweet Home 3D's 4 non-reserved test homes as a stress track (preset realhomes). Builds them
# (each resumes when rerun), runs the learning curve on the val homes (make curve: the recipe chosen on the val tracks,
# $(CATALOG_RECIPE), and LWL on the first 5/10/20/40 catalog homes), then scores the curve's largest point against
# every baseline on each track (LWL trained on the same homes; `actloc` the network's own answer, `actloc_counted`
# beside it with COUNT_WEIGHT), logs each scoring in $(BENCH_OUT)/test_log.tsv, copies the reports into $(BENCH_OUT)/,
# $(BENCH_OUT)/catalog/test/ and $(BENCH_OUT)/realhomes/test/ (committed), writes the tracks side by side
# ($(BENCH_OUT)/tracks.md) and publishes the model as the pretrained one. One torch thread: on a busy 2-core machine two
# threads make the per-view baselines' tiny MLP calls ~25x slower.
BENCH_OUT := benchmarks/results
RECIPE := $(BENCH_OUT)/recipe.json
CATALOG_RECIPE := $(BENCH_OUT)/catalog/recipe.json
REAL_HOMES := data/sources/sweethome
HELDOUT_SEEDS := 1004,1006,1007,1008,1009,1010,1011,1012,1018,1019,2000,2001,2002,2003,2004,2005
CATALOG_ROOT ?= data/catalog
CURVE_VERSION ?= catalog52
PROC_TRACK ?= data/benchmark:heldout
BENCH_SIZE ?= 40
# ActLoc's count weight (model.methods.count_weighted), chosen on both val tracks for the curve's 5/10/20-home models
# (benchmarks/results/catalog/count_weight_val.txt); COUNT_WEIGHT=0 scores the network's own answer
COUNT_WEIGHT ?= 16
# the curve's BENCH_SIZE-home point: "RUN_FOLDER SUBSET_VERSION" (its model, and the homes its LWL trains on)
BENCH_POINT = $(BIN)/python -m benchmarks.learning_curve --root $(CATALOG_ROOT) --version $(CURVE_VERSION) --point-of $(BENCH_SIZE)
benchmark: setup catalog sealed
	$(BIN)/actloc scene sweethome --out $(REAL_HOMES)
	$(BIN)/actloc build --preset realhomes --meshes $(REAL_HOMES) --version realhomes
	$(MAKE) curve
	@set -e; point=$$($(BENCH_POINT)); set -- $$point; \
	  OMP_NUM_THREADS=1 $(BIN)/actloc evaluate --preset benchmark --version heldout --model $$1/best.pt --fit-root $(CATALOG_ROOT) \
	    --fit-version $$2 --out reports --log $(BENCH_OUT)/test_log.tsv --recipe $(CATALOG_RECIPE) --count-weight $(COUNT_WEIGHT); \
	  last=$$(ls -d reports/heldout/*/ | sort | tail -1); mkdir -p $(BENCH_OUT); rm -f $(BENCH_OUT)/locmap_*.png; \
	  cp "$$last"report.md "$$last"results.json "$$last"*.png $(BENCH_OUT)/; \
	  OMP_NUM_THREADS=1 $(BIN)/actloc evaluate --preset realhomes --model $$1/best.pt --fit-root $(CATALOG_ROOT) --fit-version $$2 \
	    --out reports --log $(BENCH_OUT)/test_log.tsv --recipe $(CATALOG_RECIPE) --count-weight $(COUNT_WEIGHT); \
	  last=$$(ls -d reports/realhomes/*/ | sort | tail -1); mkdir -p $(BENCH_OUT)/realhomes/test; \
	  cp "$$last"report.md "$$last"results.json "$$last"*.png $(BENCH_OUT)/realhomes/test/; \
	  OMP_NUM_THREADS=1 $(BIN)/actloc evaluate --preset catalog-heldout --version catalog-heldout --model $$1/best.pt --fit-root $(CATALOG_ROOT) \
	    --fit-version $$2 --out reports --log $(BENCH_OUT)/test_log.tsv --recipe $(CATALOG_RECIPE); \
	  last=$$(ls -d reports/catalog-heldout/*/ | sort | tail -1); mkdir -p $(BENCH_OUT)/catalog/test; \
	  cp "$$last"report.md "$$last"results.json "$$last"*.png $(BENCH_OUT)/catalog/test/; \
	  $(BIN)/python -m model.tracks procedural=$(BENCH_OUT)/results.json catalog=$(BENCH_OUT)/catalog/test/results.json \
	    real-stress=$(BENCH_OUT)/realhomes/test/results.json --out $(BENCH_OUT)/tracks.md; \
	  $(BIN)/python -m benchmarks.pretrained --run $$1 --recipe $(CATALOG_RECIPE) --count-weight $(COUNT_WEIGHT); \
	  echo "reports: $(BENCH_OUT)/report.md, $(BENCH_OUT)/realhomes/test/report.md, $(BENCH_OUT)/tracks.md"

# The sealed test split (docs/protocol.md), built before anything is tuned beside it: the benchmark's 10 val and 6 sealed
# procedural test homes (version heldout), and the catalog track's 2 val and 6 sealed test homes (preset
# catalog-heldout: catalog110, catalog111, catalog301..306). Resumes when rerun.
HELDOUT_HOMES := data/sources/catalog-heldout
SEALED_ARGS ?=  # e.g. --keep-work: the map folders the failure and label-noise studies read (~30 MB a home)
sealed: setup
	@mkdir -p $(HELDOUT_HOMES); for s in 110 111 301 302 303 304 305 306; do f=$(HELDOUT_HOMES)/catalog$$s.sh3d; [ -f $$f ] || \
	  $(BIN)/actloc scene generate --generator catalog --seed $$s --rooms $$((4 + s % 4)) --out $$f > /dev/null || exit 1; done
	$(BIN)/actloc build --preset benchmark --version heldout --seeds $(HELDOUT_SEEDS) $(SEALED_ARGS)
	$(BIN)/actloc build --preset catalog-heldout --meshes $(HELDOUT_HOMES) --version catalog-heldout $(SEALED_ARGS)

# The catalog generator's homes (preset catalog): seeds 101..152, 4-7 rooms each, written once as .sh3d files and built
# like the real homes (resumes when rerun; a home that fails the map's gate is named in the version's notes).
CATALOG_HOMES := data/sources/catalog
catalog: setup
	@mkdir -p $(CATALOG_HOMES); for s in $$(seq 101 152); do f=$(CATALOG_HOMES)/catalog$$s.sh3d; [ -f $$f ] || \
	  $(BIN)/actloc scene generate --generator catalog --seed $$s --rooms $$((4 + s % 4)) --out $$f > /dev/null || exit 1; done
	$(BIN)/actloc build --preset catalog --meshes $(CATALOG_HOMES) --version catalog52

# The learning curve (benchmarks/learning_curve.py): the catalog recipe and LWL trained on the first 5, 10, 20, 40 catalog
# homes, each scored on the procedural and real test tracks; resumes. CATALOG_ROOT/CURVE_VERSION/PROC_TRACK override
# where the data is (make benchmark builds all three first).
curve: setup
	OMP_NUM_THREADS=1 $(BIN)/python -m benchmarks.learning_curve --root $(CATALOG_ROOT) --version $(CURVE_VERSION) \
	  --recipe $(CATALOG_RECIPE) --test-track procedural=$(PROC_TRACK) --test-track real=data/realhomes:realhomes \
	  --out $(BENCH_OUT) --log $(BENCH_OUT)/test_log.tsv --count-weight $(COUNT_WEIGHT)

# The protocol's recipe choice: candidate recipes trained on the benchmark's train homes and compared on its 4 val
# homes (never the test homes); the winner goes to $(RECIPE), the candidates' figures to $(BENCH_OUT)/recipes.txt.
RECIPES ?= 1,6
recipes: setup
	$(BIN)/actloc build --preset benchmark --version benchmark
	OMP_NUM_THREADS=2 $(BIN)/python -m benchmarks.recipe --root data/benchmark --version benchmark --recipes $(RECIPES)

# Planning evaluation (preset "planning"): the benchmark's val homes and six test homes, one OMPL path each,
# every 20 cm waypoint labelled; every planner scored with the benchmark's model (make benchmark first) and LWL trained
# on the benchmark's train split; the report goes to benchmarks/results/planning/. LWL-local's 10 views per waypoint is
# the time budget measured here (ActLoc's ~15 ms per waypoint with its visibility input / LWL's ~1.5 ms per view),
# fixed so the report repeats. It does not bind on the 6x18 grid: a view has at most 9 cells within 30 degrees.
planning: setup
	$(BIN)/actloc build --preset planning --version planning
	@set -e; point=$$($(BENCH_POINT)); set -- $$point; \
	  OMP_NUM_THREADS=1 $(BIN)/actloc plan evaluate --preset planning --version planning --model $$1/best.pt \
	  --lwl-root $(CATALOG_ROOT) --lwl-version $$2 --lwl-budget-views 10 --out $(BENCH_OUT)/planning \
	  --log $(BENCH_OUT)/test_log.tsv --recipe $(CATALOG_RECIPE) --count-weight $(COUNT_WEIGHT)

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
