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

# The benchmark (the protocol: docs/protocol.md). ActLoc and every learned baseline (LWL, gbdt, the prior, FIF's variant
# choice) train on the catalog generator's homes 101-114 (version $(TRAIN_VERSION) of preset catalog); the recipe is
# chosen on val (model.protocol.recipes: candidates $(SEALED_RECIPES), $(EPOCHS) epochs, chosen by the mean over the procedural val
# homes and the training version's own val split); the chosen run and the paper-faithful ablation (recipe 1) are then
# scored on each sealed test track (make sealed: the procedural benchmark's 6 sealed homes, the catalog track's 6) and on
# Sweet Home 3D's 4 non-reserved test homes as a stress track (preset realhomes), each scoring logged in
# $(BENCH_OUT)/test_log.tsv; the reports go to $(BENCH_OUT)/sealed/<track>/ (committed), side by side in
# $(BENCH_OUT)/tracks.md, and the chosen run becomes the pretrained model, its learned baselines fitted beside it
# (baselines.pt). Every step resumes when rerun; a scoring rerun is a new line in the log. One torch thread per scoring:
# on a busy 2-core machine two threads make the per-view baselines' tiny MLP calls ~25x slower.
BENCH_OUT := benchmarks/results
RECIPE := $(BENCH_OUT)/recipe.json
CATALOG_RECIPE := $(BENCH_OUT)/catalog/recipe.json
REAL_HOMES := data/sources/sweethome
HELDOUT_SEEDS := 1004,1006,1007,1008,1009,1010,1011,1012,1018,1019,2000,2001,2002,2003,2004,2005
CATALOG_ROOT ?= data/catalog
CURVE_VERSION ?= catalog52
PROC_TRACK ?= data/benchmark:heldout
TRAIN_HOMES := data/sources/catalog14
TRAIN_VERSION ?= catalog14
SEALED_RECIPES ?= 1,6,16,18,19,20
EPOCHS ?= 8
# the test-time count weight of the learning curve's scorings (0: the network's own answer)
COUNT_WEIGHT ?= 0
TRAIN_REGISTRY := models/$(TRAIN_VERSION)
TRAIN_RECIPE := $(BENCH_OUT)/$(TRAIN_VERSION)/recipe.json
SEALED_TRACKS := "benchmark heldout data/benchmark procedural" "catalog-heldout catalog-heldout $(CATALOG_ROOT) catalog" \
  "realhomes realhomes data/realhomes real-stress"
benchmark: setup sealed
	@mkdir -p $(TRAIN_HOMES); for s in $$(seq 101 114); do f=$(TRAIN_HOMES)/catalog$$s.sh3d; [ -f $$f ] || \
	  $(BIN)/actloc scene generate --generator catalog --seed $$s --rooms $$((4 + s % 4)) --out $$f > /dev/null || exit 1; done
	$(BIN)/actloc build --preset catalog --meshes $(TRAIN_HOMES) --version $(TRAIN_VERSION)
	$(BIN)/actloc scene sweethome --out $(REAL_HOMES)
	$(BIN)/actloc build --preset realhomes --meshes $(REAL_HOMES) --version realhomes
	OMP_NUM_THREADS=2 $(BIN)/actloc protocol recipe --root $(CATALOG_ROOT) --version $(TRAIN_VERSION) --recipes $(SEALED_RECIPES) --epochs $(EPOCHS) \
	  --registry $(TRAIN_REGISTRY) --out $(BENCH_OUT)/$(TRAIN_VERSION) --val-track procedural=$(PROC_TRACK) --own-val-track catalog
	@set -e; run=$(TRAIN_REGISTRY)/$$($(BIN)/python -c "import json; print(json.load(open('$(TRAIN_RECIPE)'))['name'])"); \
	  for track in $(SEALED_TRACKS); do set -- $$track; \
	    OMP_NUM_THREADS=1 $(BIN)/actloc evaluate --preset $$1 --version $$2 --root $$3 --model $$run/best.pt,$(TRAIN_REGISTRY)/recipe-1/best.pt \
	      --fit-root $(CATALOG_ROOT) --fit-version $(TRAIN_VERSION) --levels 0,30,60,90 --out reports --log $(BENCH_OUT)/test_log.tsv --recipe $(TRAIN_RECIPE); \
	    last=$$(ls -d reports/$$2/*/ | sort | tail -1); mkdir -p $(BENCH_OUT)/sealed/$$4; rm -f $(BENCH_OUT)/sealed/$$4/*.png; \
	    cp "$$last"report.md "$$last"results.json "$$last"*.png $(BENCH_OUT)/sealed/$$4/; done; \
	  $(BIN)/python -m model.reports.tracks procedural=$(BENCH_OUT)/sealed/procedural/results.json catalog=$(BENCH_OUT)/sealed/catalog/results.json \
	    real-stress=$(BENCH_OUT)/sealed/real-stress/results.json --out $(BENCH_OUT)/tracks.md; \
	  $(BIN)/actloc protocol release --run $$run --recipe $(TRAIN_RECIPE); \
	  echo "reports: $(BENCH_OUT)/sealed/*/report.md, $(BENCH_OUT)/tracks.md"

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

# The learning curve (model/protocol/learning_curve.py): the catalog recipe and LWL trained on the first 5, 10, 20, 40 catalog
# homes, each scored on the procedural and real test tracks; resumes. CATALOG_ROOT/CURVE_VERSION/PROC_TRACK override
# where the data is (make benchmark builds all three first).
curve: setup
	OMP_NUM_THREADS=1 $(BIN)/actloc protocol curve --root $(CATALOG_ROOT) --version $(CURVE_VERSION) \
	  --recipe $(CATALOG_RECIPE) --test-track procedural=$(PROC_TRACK) --test-track real=data/realhomes:realhomes \
	  --out $(BENCH_OUT) --log $(BENCH_OUT)/test_log.tsv --count-weight $(COUNT_WEIGHT)

# The protocol's recipe choice: candidate recipes trained on the benchmark's train homes and compared on its 4 val
# homes (never the test homes); the winner goes to $(RECIPE), the candidates' figures to $(BENCH_OUT)/recipes.txt.
RECIPES ?= 1,6
recipes: setup
	$(BIN)/actloc build --preset benchmark --version benchmark
	OMP_NUM_THREADS=2 $(BIN)/actloc protocol recipe --root data/benchmark --version benchmark --recipes $(RECIPES)

# Planning evaluation (preset "planning"): the benchmark's val homes and six test homes, one OMPL path each,
# every 20 cm waypoint labelled; every planner scored with the benchmark's model (the pretrained one: make benchmark
# first) and LWL trained on the same homes ($(TRAIN_VERSION)); the report goes to benchmarks/results/planning/. LWL-local's 10 views per waypoint is
# the time budget measured here (ActLoc's ~15 ms per waypoint with its visibility input / LWL's ~1.5 ms per view),
# fixed so the report repeats. It does not bind on the 6x18 grid: a view has at most 9 cells within 30 degrees.
planning: setup
	$(BIN)/actloc build --preset planning --version planning
	OMP_NUM_THREADS=1 $(BIN)/actloc plan evaluate --preset planning --version planning --model models/pretrained/actloc.pt \
	  --lwl-root $(CATALOG_ROOT) --lwl-version $(TRAIN_VERSION) --lwl-budget-views 10 --out $(BENCH_OUT)/planning \
	  --log $(BENCH_OUT)/test_log.tsv --recipe $(TRAIN_RECIPE)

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
	$(BIN)/python -m pytest -q -m "not slow and not integration" --timeout 60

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
