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

# The benchmark (the protocol: docs/protocol.md), the Prefect flow `benchmark` (flows/benchmark.py; `actloc benchmark
# --list` prints its steps and which are done): the sealed test split's homes and versions; ActLoc and every learned
# baseline train on the catalog generator's homes 101-114 (version catalog14); the recipe is chosen on val (candidates
# $(SEALED_RECIPES), $(EPOCHS) epochs); the chosen run and the paper-faithful ablation (recipe 1) are scored once on each
# sealed track (the procedural benchmark's 6 sealed homes, the catalog track's 6, Sweet Home 3D's 4 non-reserved test
# homes as a stress track), each scoring logged in benchmarks/results/test_log.tsv and kept in benchmarks/results/sealed/;
# the tracks side by side in benchmarks/results/tracks.md; the chosen run becomes the pretrained model with its learned
# baselines fitted beside it. Every step already done is skipped: a scoring whose track already holds the same
# checkpoints' results is never run again. One torch thread per scoring: on a busy 2-core machine two threads make the
# per-view baselines' tiny MLP calls ~25x slower.
BENCH_OUT := benchmarks/results
RECIPE := $(BENCH_OUT)/recipe.json
CATALOG_RECIPE := $(BENCH_OUT)/catalog/recipe.json
CATALOG_ROOT ?= data/catalog
CURVE_VERSION ?= catalog52
PROC_TRACK ?= data/benchmark:heldout
TRAIN_VERSION ?= catalog14
SEALED_RECIPES ?= 1,6,16,18,19,20
EPOCHS ?= 8
# the test-time count weight of the learning curve's scorings (0: the network's own answer)
COUNT_WEIGHT ?= 0
TRAIN_RECIPE := $(BENCH_OUT)/$(TRAIN_VERSION)/recipe.json
benchmark: setup
	$(BIN)/actloc benchmark --recipes $(SEALED_RECIPES) --epochs $(EPOCHS)

# The sealed test split (docs/protocol.md), built before anything is tuned beside it: the benchmark's 10 val and 6 sealed
# procedural test homes (version heldout), and the catalog track's 2 val and 6 sealed test homes (preset
# catalog-heldout: catalog110, catalog111, catalog301..306); the benchmark flow's first steps. Resumes when rerun. (The
# failure and label-noise studies read the map folders a build keeps with `actloc build ... --keep-work`.)
sealed: setup
	$(BIN)/actloc benchmark --only homes-catalog-heldout,build-heldout,build-catalog-heldout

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

# the unit tier on both cores (pytest-xdist): no server, build, SfM run or session fixture to share
test-fast: setup
	$(BIN)/python -m pytest -q -n 2 -m "not slow and not integration" --timeout 60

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

clean:  # training runs and reports; the committed models/pretrained/ stays
	rm -rf data/default data/dataset reports
	find models -mindepth 1 -maxdepth 1 ! -name pretrained -exec rm -rf {} + 2>/dev/null || true
