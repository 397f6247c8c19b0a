"""Named pipeline presets: the one place that says what a build, a training run and an evaluation use by default.

The build flow, the train and evaluate flows, the `actloc` command line (whose help prints these values) and the
Makefile (``PRESET=...``) all read a preset; a parameter given explicitly wins over it. Stage configs
(``LabelConfig``, ``TrainConfig``, ...) keep their own defaults for direct library use; a preset states the
values that differ from them. Light on purpose: no stage or Prefect import, so ``actloc --help`` stays fast.
"""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace

from pipeline.contract import DEFAULT_LEVELS, GRID_SHAPE
from pipeline.errors import InputError


@dataclass(frozen=True)
class Preset:
    name: str
    # where things go
    root: str = "data/dataset"
    registry: str = "models"
    reports: str = "reports"
    # build: procedural scenes, their maps and labels
    scenes: int = 4
    first_seed: int = 0
    seeds: tuple[int, ...] = ()  # explicit procedural seeds instead of `scenes` from `first_seed`
    rooms: int = 4  # >= 3: a corridor, a plain room and a wall of one repeated tile
    waypoints: int = 6  # per scene
    mapping_points: int = 24  # per scene, 10 images each
    sparsity: tuple[int, ...] = DEFAULT_LEVELS
    grid: tuple[int, int] = GRID_SHAPE
    paths: int = 0  # OMPL paths per scene, every waypoint labelled (planning evaluation)
    workers: int = 2  # local Dask workers, one core each
    split: tuple[float, float, float] = (0.8, 0.1, 0.1)  # train/val/test fractions of the scenes
    split_seed: int = 0
    # procedural seeds held out as val / test, every other scene train (instead of `split`): a benchmark keeps its
    # held-out homes when training homes are added
    val_seeds: tuple[int, ...] = ()
    test_seeds: tuple[int, ...] = ()
    # the same for any scene by its name (a mesh's file stem, ``seed1004`` for a procedural one)
    val_scenes: tuple[str, ...] = ()
    test_scenes: tuple[str, ...] = ()
    # when the build as a whole fails: all-failed (publish what was built), any-failed (publish nothing unless every
    # scene was built: a benchmark must not train or score on a subset of its homes; rerun to resume), never
    fail_if: str = "all-failed"
    # pipeline overrides ({"map": {...}, "labels": {...}}, as `actloc build --set` gives them; --set wins key by key)
    overrides: dict = field(default_factory=dict)
    # training (model.train.TrainConfig fields) and evaluation
    train: dict = field(default_factory=lambda: {"epochs": 15, "size": "small", "levels": DEFAULT_LEVELS})
    eval_levels: tuple[int, ...] = DEFAULT_LEVELS
    lwl_epochs: int = 300  # at most (early stopping on val), as LWL's reference

    @property
    def version(self) -> str:
        """The dataset version that training and evaluation read by default (make run publishes it under this name)."""
        return self.name


BENCHMARK_VAL = (1007, 1012, 1018, 1019)  # the benchmark's first val homes (procedural seeds)
# The first six test homes: each scored 16 times by 8-9 checkpoints before the sealed split, so val since (docs/protocol.md)
SPENT_TEST = (1004, 1006, 1008, 1009, 1010, 1011)
# The sealed test split (docs/protocol.md): seeds no build, test or benchmark had used, built before anything was tuned on
# the homes beside them; a method is scored on it once, after its recipe is frozen (benchmarks/results/test_log.tsv)
SEALED_TEST = (2000, 2001, 2002, 2003, 2004, 2005)
HELDOUT_VAL = BENCHMARK_VAL + SPENT_TEST

PRESETS: dict[str, Preset] = {
    "default": Preset("default"),  # the embedded default: make run, minutes on a laptop
    # make benchmark: >= 6 held-out test scenes x 42 waypoints per sparsity level; multi-room homes whose walls
    # hide landmarks, a plain room, a corridor and a repeated tile in each; sparsity up to 90 %.
    "benchmark": Preset(
        "benchmark",
        root="data/benchmark",
        registry="models/benchmark",
        seeds=tuple(range(1000, 1020)) + SEALED_TEST,  # not the default's or the tests' scenes
        waypoints=42,
        sparsity=(0, 30, 60, 90),
        # 10 train / 10 val / 6 sealed test homes, held out by seed: the test homes were drawn before any of their labels
        # existed and never change when homes are added (the protocol compares recipes on >= 4 val homes: docs/protocol.md).
        val_seeds=HELDOUT_VAL,
        test_seeds=SEALED_TEST,
        fail_if="any-failed",  # a home lost to a failure stops `make benchmark` before training (a rerun resumes)
        # the recipe chosen on val (model.protocol.recipes; its figures: benchmarks/results/recipes.txt, which compares the
        # candidates at these 15 epochs)
        train={"epochs": 15, "size": "small", "levels": (0, 30, 60, 90), "rotate": False, "max_cameras": 64, "visibility": True},
        eval_levels=(0, 30, 60, 90),
    ),
    # Planning evaluation on the benchmark's held-out homes: its val and test scenes, one OMPL path each, every
    # 20 cm waypoint labelled at the benchmark's levels. The val homes tune the Mahalanobis planner's lambda; the six test
    # homes score the planners. LWL trains on the benchmark's train split. A version of its own, not paths inside the
    # benchmark's build: a path is some 50 waypoints to label, and a shard with paths has another address (its
    # homes would be rebuilt). More held-out homes (seeds no benchmark split holds) can be added to test_seeds.
    "planning": Preset(
        "planning",
        root="data/planning",
        registry="models/benchmark",
        seeds=BENCHMARK_VAL + SPENT_TEST,
        waypoints=2,
        sparsity=(0, 30, 60, 90),
        paths=1,
        val_seeds=BENCHMARK_VAL,  # val scenes of the benchmark (evaluation refuses them as test scenes)
        # the benchmark's first test homes, with paths: spent for selection, never trained on (planning keeps them until a
        # sealed planning split is labelled)
        test_seeds=SPENT_TEST,
        fail_if="any-failed",
        eval_levels=(0, 30, 60, 90),
    ),
}
# Real homes: six of Sweet Home 3D's example homes (`actloc scene sweethome` writes them; the three reserved ones never),
# labelled like the benchmark's: `actloc build --preset realhomes --meshes DIR`. Two val, four test, drawn by rng(26) from the
# sorted names before any label existed. As the program ships them (flat colours, no textures) not every home maps yet.
REAL_VAL = ("1BedroomApartmentWithRoundWall", "3BedroomHouseWithAttic")
REAL_TEST = ("2BedroomApartmentWithBowWindow", "2BedroomHouseWithBasement", "3BedroomHouseWithMezzanine", "4BedroomHouse")
PRESETS["realhomes"] = Preset(
    "realhomes",
    root="data/realhomes",
    registry="models/benchmark",
    waypoints=42,
    sparsity=(0, 30, 60, 90),
    val_scenes=REAL_VAL,
    test_scenes=REAL_TEST,
    fail_if="any-failed",
    eval_levels=(0, 30, 60, 90),
    # homes drawn in the program are plainer than ours: one mapping point per 1 m2 of floor, not 5; homes trained on for
    # this track are mapped the same way. The map's landmark floor (500) was set for our procedural homes' thousands of
    # landmarks: a plain real home's correct map can hold fewer (the basement house's does), and a sparse map is what makes
    # a real home hard, not a reason to leave it out. A gate, so the shards keep their addresses.
    overrides={"map": {"capture": {"area_per_point_m2": 1.0}, "sfm": {"min_landmarks": 300}}},
)
# Homes of the catalog generator (`actloc scene generate --generator catalog`, pipeline/scenes/homegen.py: furnished from Sweet
# Home 3D's catalog, plain paint, rooms of varied size), labelled like the real homes: the training homes for both
# tracks (`make catalog` writes seeds 101..152 and builds them). catalog110 and catalog111 pick a run's epoch; the recipe
# is chosen on the procedural and real val tracks (docs/protocol.md). A home that fails the map's gate is left out and
# named in the version's notes (a training set, not a benchmark's fixed homes).
CATALOG_VAL = ("catalog110", "catalog111")
PRESETS["catalog"] = replace(
    PRESETS["realhomes"],  # labelled and mapped like the real homes; its own splits, failure rule and landmark floor
    name="catalog",
    root="data/catalog",
    registry="models/catalog",
    val_scenes=CATALOG_VAL,
    test_scenes=(),
    fail_if="all-failed",
    overrides={"map": {"capture": {"area_per_point_m2": 1.0}}},
)
# The catalog track's held-out homes: catalog110 and catalog111 (val) and six sealed test homes, seeds the catalog
# generator had never been given (``make sealed`` writes them; a home that fails the map's gate would be replaced by
# the next seed, named in the version's notes). Mapped and labelled like every catalog home (same shard addresses).
CATALOG_TEST = tuple(f"catalog{s}" for s in range(301, 307))
PRESETS["catalog-heldout"] = replace(PRESETS["catalog"], name="catalog-heldout", val_scenes=CATALOG_VAL, test_scenes=CATALOG_TEST, fail_if="any-failed")
DEFAULT = PRESETS["default"]
BUILD_FIELDS = ("root", "scenes", "first_seed", "seeds", "rooms", "waypoints", "mapping_points", "sparsity", "grid", "paths", "workers")
BUILD_FIELDS += ("split", "split_seed", "val_seeds", "test_seeds", "val_scenes", "test_scenes", "fail_if")


def get(name: str) -> Preset:
    if name not in PRESETS:
        raise InputError("--preset", f"is {name!r}", f"Use one of {', '.join(PRESETS)}.")
    return PRESETS[name]


def fill(preset: str, given: dict, names: tuple[str, ...]) -> dict:
    """``given`` (None = not given) with every missing one of ``names`` taken from the preset."""
    p = get(preset)
    known = {f.name for f in fields(Preset)}
    return {k: (given[k] if given.get(k) is not None else getattr(p, k)) for k in names if k in known} | {
        k: v for k, v in given.items() if k not in known and v is not None
    }
