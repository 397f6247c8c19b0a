"""A scene's build DAG as data: one Prefect task per stage and the table ``STAGES`` that the build's driver walks.

prepare -> map -> levels ───────────────┬─> chunk x N (join) ─┬─> finish (join) -> shard
        └> waypoints -> describe x N ───┘                      │
           levels -> paths -> path-chunk x M ──────────────────┘

The waypoints come from the scene alone, so their views are rendered and described (SIFT) while the map is built;
a chunk then matches and solves against every level.

Each ``Stage`` says what it runs (``task``), after what (``after``: a stage starts once its predecessor's task
returned; a ``join`` stage once every task of every stage before it has), with which arguments (``args``: one
dict per task, so a stage can fan out over its predecessor's result), the file that says it is done (``output``),
its timeout from the scene's configs, what the scene keeps of its result (``keep``) and which timings it reports.
Adding a stage is a task, its entry here and a test; see docs/architecture.md.

How a stage resumes: a scene whose shard exists is skipped by its content address (``prepare``); inside an
unfinished scene a cached stage's result is Prefect's, keyed by its inputs and the stage code (``cache_key``),
and taken only while its ``output`` exists and no stage before it ran again (the cache knows inputs by path, not
by content: a rebuilt map makes what was computed from the old one stale).
"""

from __future__ import annotations

import ast
import functools
import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from prefect import get_run_logger, task

from flows.config import jsonable
from pipeline.contract import FEATURES_DIR, LEVELS_FILE, MAPS_DIR, PATHS_DIR, VIEWPOINTS_DIR, WAYPOINTS_FILE, chunk_name
from pipeline.errors import InputError, StageFailed

CACHE_DIR = ".prefect-cache"  # under the root
OWN_PACKAGES = {"pipeline", "storage"}  # the packages the hash covers, whose import paths it ignores


def _code_of(source: str) -> str:
    """A module's code as the interpreter runs it, less what does not change what it computes: comments, docstrings,
    layout, and where and in which order it imports the project's own modules (``from pipeline.x.y import f as g``
    counts as ``f as g``; every such module is hashed itself). So moving a stage into a subpackage, or rewording its
    docs, keeps the cache; changing a line of code drops it."""

    class Strip(ast.NodeTransformer):
        def __init__(self):
            self.own: set[str] = set()

        def visit_ImportFrom(self, node):
            if node.level or (node.module or "").split(".")[0] in OWN_PACKAGES:
                self.own.update(f"{a.name} as {a.asname}" for a in node.names)
                return None
            return node

        def visit_Import(self, node):
            own = [a for a in node.names if a.name.split(".")[0] in OWN_PACKAGES]
            self.own.update(f"{a.name.rsplit('.', 1)[-1]} as {a.asname}" for a in own)
            node.names = [a for a in node.names if a not in own]
            return node if node.names else None

        def generic_visit(self, node):
            body = getattr(node, "body", None)
            if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and body:
                if isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str):
                    node.body = body[1:]  # a dump, not code: an empty body is fine
            return super().generic_visit(node)

    strip = Strip()
    tree = strip.visit(ast.parse(source))
    return ast.dump(tree) + repr(sorted(strip.own))


_EMPTY = _code_of("")


def code_hash(top: Path) -> str:
    """The code under ``top`` a cached result depends on: every module of pipeline/ (its subpackages too) and the
    shard writer, each by its file name and its code (``_code_of``)."""
    # pipeline's modules by name and code, not by path or the file system's listing order (two modules of one name sort
    # the same anywhere), then the shard writer's
    codes = sorted((f.name, _code_of(f.read_text())) for f in (top / "pipeline").rglob("*.py"))
    codes += [(f.name, _code_of(f.read_text())) for f in (top / "storage" / "layout.py", top / "storage" / "shards.py")]
    h = hashlib.sha256()
    for name, code in codes:
        if name != "__init__.py" or code != _EMPTY:  # a room's empty (or docstring-only) __init__ adds nothing
            h.update(name.encode() + code.encode())
    return h.hexdigest()[:16]


@functools.cache
def stage_code_hash() -> str:
    """This checkout's ``code_hash``, once per process: a commit that touches only docs, tests, flows, the model or the
    readers keeps the cache, and so does moving a stage between pipeline's rooms."""
    return code_hash(Path(__file__).resolve().parent.parent)


def cache_key(context, parameters: dict) -> str:
    """Hashed (a '/' in a key breaks result storage): the task, its inputs except the run label, the stage code."""
    inputs = {k: v for k, v in parameters.items() if k != "label"}
    blob = json.dumps([context.task.name, inputs, stage_code_hash()], sort_keys=True, default=jsonable)
    return f"{context.task.name}-{hashlib.sha256(blob.encode()).hexdigest()[:32]}"


def _transient(task, task_run, state) -> bool:
    """Retry only what may pass on a second try: bad input and failed quality gates are final."""
    return not isinstance(state.data, (InputError, StageFailed))


_cached = dict(cache_key_fn=cache_key, persist_result=True, retries=1, retry_delay_seconds=2, retry_condition_fn=_transient)


# ------------------------------------------------------------------------------------------------ tasks
@task(name="prepare-scene", task_run_name="prepare-{label}", retries=1, retry_condition_fn=_transient)
def prepare_scene(label: str, source: dict, root: str) -> dict:
    """A procedural scene is generated into <root>/sources (deterministic bytes); a mesh is used where it is."""
    from storage.shards import scene_id_of

    if source["kind"] == "procedural":
        from pipeline.scenes import scenegen

        path = Path(root) / "sources" / "procedural" / f"rooms{source['rooms']}-seed{source['seed']:04d}.glb"
        if not path.exists():  # written whole or not at all
            scenegen.main(scenegen.SceneConfig(seed=source["seed"], rooms=source["rooms"]), path)
    else:
        path = Path(source["path"])
        if not path.is_file():
            raise InputError(path, "is not a readable file", "Check the mesh path or glob.")
    return {"path": str(path), "scene_id": scene_id_of(path)}


@task(name="build-map", task_run_name="map-{label}", **_cached)
def build_map(label: str, scene_path: str, scene_id: str, out: str, cfg) -> dict:
    import pycolmap

    from pipeline.maps import mapping

    pycolmap.logging.minloglevel = 2
    s = mapping.main(Path(scene_path), Path(out), cfg)
    get_run_logger().info("%s: %d/%d registered, align median %.1f mm, %.0f s", label, s.registered, s.images, 1000 * s.align_median_m, s.seconds)
    return {"registered": s.registered, "images": s.images, "landmarks": s.landmarks, "align_median_m": s.align_median_m, "seconds": s.seconds}


@task(name="sample-waypoints", task_run_name="waypoints-{label}", **_cached)
def sample_waypoints(label: str, scene_path: str, out: str, cfg) -> dict:
    from pipeline.labelling import labels

    t0 = time.perf_counter()
    chunks = labels.plan_waypoints(Path(scene_path), Path(out), cfg)
    return {"chunks": chunks, "seconds": time.perf_counter() - t0}


@task(name="describe-views", task_run_name="describe-{label}", **_cached)
def describe_chunk(label: str, scene_path: str, out: str, chunk_id: int, cfg, features, intrinsics) -> dict:
    from pipeline.labelling import labels

    return labels.describe_chunk(Path(scene_path), Path(out), chunk_id, cfg, features, intrinsics)


@task(name="sparsify-map", task_run_name="levels-{label}", **_cached)
def sparsify_levels(label: str, scene_path: str, map_dir: str, out: str, cfg) -> dict:
    from pipeline.labelling import labels

    t0 = time.perf_counter()
    map_dirs = labels.sparsify_levels(Path(scene_path), Path(map_dir), Path(out), cfg)
    return {"map_dirs": map_dirs, "seconds": time.perf_counter() - t0}


@task(name="sample-paths", task_run_name="paths-{label}", **_cached)
def sample_paths(label: str, scene_path: str, map_dir: str, out: str, cfg, path_cfg) -> dict:
    from pipeline.labelling import labels

    chunks = labels.sample_path_waypoints(Path(scene_path), Path(map_dir), Path(out), cfg, path_cfg)
    report = json.loads((Path(out) / "paths.json").read_text())
    get_run_logger().info("%s: paths %s", label, ", ".join(f"{p['length_m']} m" if "length_m" in p else p["failed"] for p in report["paths"]))
    return {"chunks": chunks}


@task(name="label-chunk", task_run_name="label-{label}", **_cached)
def label_chunk(label: str, scene_path: str, map_dirs: dict, out: str, chunk_id: int, cfg) -> dict:
    from pipeline.labelling import labels

    return labels.label_chunk(Path(scene_path), map_dirs, Path(out), chunk_id, cfg)


@task(name="finish-labels", task_run_name="finish-{label}", **_cached)
def finish_labels(label: str, scene_path: str, map_dirs: dict, out: str, cfg, paths_out: str = "") -> dict:
    from pipeline.contract import HEADLINE
    from pipeline.labelling import labels

    if paths_out:
        labels.finish(Path(scene_path), map_dirs, Path(paths_out), cfg)
    s = labels.finish(Path(scene_path), map_dirs, Path(out), cfg)
    get_run_logger().info("%s: %d waypoints, success %.1f %% at %s", label, s["waypoints"], 100 * s["success_rate"][HEADLINE], HEADLINE)
    return s


@task(name="write-shard", task_run_name="shard-{label}", retries=1, retry_condition_fn=_transient)
def write_shard(label: str, root: str, scene_path: str, map_dir: str, labels_dir: str, config: dict) -> str:
    from storage.shards import write_shard as write

    return str(write(Path(root), Path(scene_path), Path(map_dir), Path(labels_dir), config))


# ------------------------------------------------------------------------------------------------ the table
@dataclass
class SceneRun:
    """One scene's way through the table: its configs, its work folder and what its stages returned."""

    label: str
    source: dict
    name: str = ""  # the source's own name (a mesh's file stem, seedN), which held-out scenes are listed by
    path: str = ""
    scene_id: str = ""
    config: dict = field(default_factory=dict)
    map_cfg: object = None
    label_cfg: object = None
    path_cfg: object = None
    timeouts: dict = field(default_factory=dict)
    root: Path | None = None
    work: Path | None = None
    keep_work: bool = False
    status: str = "pending"  # pending | ok | skipped | failed
    stage: str = ""
    reason: str = ""
    shard: str = ""
    map_dirs: dict = field(default_factory=dict)
    labels: dict = field(default_factory=dict)
    submitted: set = field(default_factory=set)  # stages whose tasks were submitted (possibly none)
    pending: dict = field(default_factory=dict)  # stage -> its tasks not yet returned
    stopped: list = field(default_factory=list)  # outputs of tasks stopped at their deadline: removed after the cluster
    ran: set = field(default_factory=set)  # cached stages that ran (not cached): what follows them must not reuse a cache
    chunks: list = field(default_factory=list)  # the label folder's chunk ids, once its waypoints are sampled
    units: int = 0  # progress units done
    cached: int = 0
    tasks: int = 0
    seconds: dict = field(default_factory=dict)

    def folder(self, *parts: str) -> str:
        return str(self.work.joinpath(*parts)) if self.work else ""

    @property
    def has_paths(self) -> bool:
        return bool(self.path_cfg is not None and self.path_cfg.paths)


def _prepared(s: SceneRun, res: dict) -> bool:
    """The scene's file is known: its work folder is named after the shard it becomes; an existing shard ends it."""
    from storage.shards import existing_shard, shard_id_of

    s.path, s.scene_id = res["path"], res["scene_id"]
    s.work = s.root / "work" / f"{s.scene_id}-{shard_id_of(s.scene_id, s.config)}"
    found = existing_shard(s.root, s.scene_id, s.config)
    if found:
        s.status, s.shard = "skipped", str(found)
        get_run_logger().info("scene %s: shard exists (%s), skipped", s.label, found.name)
    return not found


def _written(s: SceneRun, res: str) -> bool:
    s.status, s.shard = "ok", res
    if not s.keep_work:
        shutil.rmtree(s.work, ignore_errors=True)
    get_run_logger().info("scene %s: shard %s written", s.label, Path(res).name)
    return True


def _chunks(s: SceneRun, chunks: list[int], out: str, tag: str) -> list[dict]:
    common = dict(scene_path=s.path, map_dirs=s.map_dirs, out=out, cfg=s.label_cfg)
    return [dict(label=f"{s.label}{tag}-{c}", chunk_id=c, **common) for c in chunks]


def _describes(s: SceneRun) -> list[dict]:
    common = dict(scene_path=s.path, out=s.folder("labels"), cfg=s.label_cfg, features=s.map_cfg.sfm.features, intrinsics=s.map_cfg.capture.intrinsics)
    return [dict(label=f"{s.label}-{c}", chunk_id=c, **common) for c in s.chunks]


def _keep(**what: Callable) -> Callable[[SceneRun, object], bool]:
    def keep(s: SceneRun, res) -> bool:
        for attr, get in what.items():
            setattr(s, attr, get(res))
        return True

    return keep


def _views(label_cfg) -> int:
    return label_cfg.chunk * len(label_cfg.rolls) * label_cfg.grid.rows * label_cfg.grid.cols


def _levels(label_cfg) -> int:
    return len(label_cfg.sparsity) + (0 not in label_cfg.sparsity)


CHUNK_TIMINGS = {"render": "render", "extract": "extract", "match": "match", "pnp": "pnp"}


@dataclass(frozen=True)
class Stage:
    """One node of the DAG (see the module docstring)."""

    name: str  # the report's "stage" of a failure, the key of its timeout
    task: object
    args: Callable[[SceneRun, object], list[dict]]  # (scene, the predecessor's result) -> one kwargs dict per task
    timeout: Callable[..., float]  # (map_cfg, label_cfg, path_cfg) -> seconds a task may take once a worker has it
    after: tuple[str, ...] = ()
    join: bool = False  # starts once every task of every stage before it returned
    when: Callable[[SceneRun], bool] | None = None  # only for the scenes it says (None: every scene)
    output: Callable[[dict], Path] | None = None  # the file that says a task is done: missing, its cache is not taken
    stopped: Callable[[dict], Path] | None = None  # removed when a task is stopped at its deadline (default: output)
    cached: bool = True  # False: it always runs (cheap, or its output is the shard itself)
    keep: Callable[[SceneRun, object], bool] = lambda s, res: True  # what the scene keeps; False ends the scene
    timings: dict = field(default_factory=dict)  # report key -> key of the task's result, summed per scene


STAGES: tuple[Stage, ...] = (
    Stage("prepare", prepare_scene, cached=False, keep=_prepared, timeout=lambda m, lab, p: 600.0,
          args=lambda s, _: [dict(label=s.label, source=s.source, root=str(s.root))]),
    # a wide margin over what SfM costs per mapping image (incremental mapping the most; benchmarks.foundation)
    Stage("map", build_map, after=("prepare",), timeout=lambda m, lab, p: 300.0 + 5.0 * m.capture.points * m.capture.yaw_steps,
          args=lambda s, _: [dict(label=s.label, scene_path=s.path, scene_id=s.scene_id, out=s.folder("map"), cfg=s.map_cfg)],
          output=lambda kw: Path(kw["out"]) / "summary.json", stopped=lambda kw: Path(kw["out"]), timings={"map": "seconds"}),
    # waypoints come from the scene alone: they are sampled, and their views rendered and described, beside the map
    Stage("waypoints", sample_waypoints, after=("prepare",), timeout=lambda m, lab, p: 300.0,
          args=lambda s, _: [dict(label=s.label, scene_path=s.path, out=s.folder("labels"), cfg=s.label_cfg)],
          output=lambda kw: Path(kw["out"]) / WAYPOINTS_FILE, keep=_keep(chunks=lambda r: r["chunks"]), timings={"plan": "seconds"}),
    # a wide margin over what a label view costs to render and describe (benchmarks.build_profile)
    Stage("describe", describe_chunk, after=("waypoints",), timeout=lambda m, lab, p: 120.0 + 0.5 * _views(lab),
          args=lambda s, _: _describes(s), output=lambda kw: Path(kw["out"]) / FEATURES_DIR / chunk_name(kw["chunk_id"], ".npz")),
    Stage("levels", sparsify_levels, after=("map",), timeout=lambda m, lab, p: 300.0 + 120.0 * _levels(lab),
          args=lambda s, _: [dict(label=s.label, scene_path=s.path, map_dir=s.folder("map"), out=s.folder("labels"), cfg=s.label_cfg)],
          output=lambda kw: Path(kw["out"]) / MAPS_DIR / LEVELS_FILE, keep=_keep(map_dirs=lambda r: r["map_dirs"]), timings={"plan": "seconds"}),
    # a wide margin over what a label view costs per map level (render, extract, match, PnP; benchmarks.labels): a chunk
    # whose described views are gone (a resumed build) renders and describes them itself
    Stage("chunk", label_chunk, after=("levels", "describe"), join=True, timeout=lambda m, lab, p: 120.0 + 1.0 * _views(lab) * _levels(lab),
          args=lambda s, _: _chunks(s, s.chunks, s.folder("labels"), ""),
          output=lambda kw: Path(kw["out"]) / VIEWPOINTS_DIR / chunk_name(kw["chunk_id"]), timings=CHUNK_TIMINGS),
    Stage("paths", sample_paths, after=("levels",), when=lambda s: s.has_paths,
          timeout=lambda m, lab, p: 300.0 + 3.0 * p.time_s * p.paths if p else 300.0,
          args=lambda s, _: [dict(label=s.label, scene_path=s.path, map_dir=s.folder("map"), out=s.folder("labels", PATHS_DIR),
                                  cfg=s.label_cfg, path_cfg=s.path_cfg)],
          output=lambda kw: Path(kw["out"]) / WAYPOINTS_FILE),
    Stage("path-chunk", label_chunk, after=("paths",), when=lambda s: s.has_paths, timeout=lambda m, lab, p: 120.0 + 1.0 * _views(lab) * _levels(lab),
          args=lambda s, res: _chunks(s, res["chunks"], s.folder("labels", PATHS_DIR), "-path"),
          output=lambda kw: Path(kw["out"]) / VIEWPOINTS_DIR / chunk_name(kw["chunk_id"]), timings=CHUNK_TIMINGS),
    Stage("finish", finish_labels, after=("chunk", "path-chunk"), join=True, timeout=lambda m, lab, p: 300.0,
          args=lambda s, _: [dict(label=s.label, scene_path=s.path, map_dirs=s.map_dirs, out=s.folder("labels"), cfg=s.label_cfg,
                                  paths_out=s.folder("labels", PATHS_DIR) if s.has_paths else "")],
          output=lambda kw: Path(kw["out"]) / "summary.json", keep=_keep(labels=lambda r: r)),
    Stage("shard", write_shard, after=("finish",), cached=False, keep=_written, timeout=lambda m, lab, p: 600.0,
          args=lambda s, _: [dict(label=s.label, root=str(s.root), scene_path=s.path, map_dir=s.folder("map"), labels_dir=s.folder("labels"),
                                  config=s.config)]),
)  # fmt: skip
BY_NAME = {st.name: st for st in STAGES}
TIMINGS = tuple(dict.fromkeys(k for st in STAGES for k in st.timings))  # the report's stage_seconds, in DAG order
# progress units per scene: one per task of every stage that every scene has and that does not fan out, plus one per
# chunk of each stage that fans out over the chunks
PER_CHUNK = ("describe", "chunk")
FIXED_UNITS = sum(1 for st in STAGES if st.when is None and st.name not in PER_CHUNK)


def stage_timeouts(map_cfg, label_cfg, path_cfg=None) -> dict[str, float]:
    """Seconds each stage's task may take, from its expected cost with a wide margin."""
    return {st.name: st.timeout(map_cfg, label_cfg, path_cfg) for st in STAGES}


def applies(s: SceneRun, st: Stage) -> bool:
    return st.when is None or st.when(s)


def ancestors(name: str) -> set[str]:
    out, todo = set(), list(BY_NAME[name].after)
    while todo:
        a = todo.pop()
        if a not in out:
            out.add(a)
            todo.extend(BY_NAME[a].after)
    return out


def complete(s: SceneRun, name: str) -> bool:
    """Every task of the stage and of every stage before it has returned (a stage the scene does not have is)."""
    st = BY_NAME[name]
    if not applies(s, st):
        return True
    return name in s.submitted and not s.pending.get(name) and all(complete(s, a) for a in st.after)


def refresh(s: SceneRun, st: Stage, kw: dict) -> bool:
    """Run the task again instead of taking its cached result: a stage before it ran, or its output is gone."""
    return bool(s.ran & ancestors(st.name)) or (st.output is not None and not st.output(kw).exists())


def _batch(s: SceneRun, st: Stage, kws: list[dict]) -> tuple[Stage, list[dict]]:
    s.submitted.add(st.name)
    s.pending[st.name] = s.pending.get(st.name, 0) + len(kws)
    return st, kws


def start(s: SceneRun) -> list[tuple[Stage, list[dict]]]:
    """The scene's first batch: the stages that follow nothing."""
    return [_batch(s, st, st.args(s, None)) for st in STAGES if not st.after]


def following(s: SceneRun, done: Stage, res) -> list[tuple[Stage, list[dict]]]:
    """What to submit once a task of ``done`` returned ``res``: the stages after it (a batch each, possibly empty)
    and the joins that are ready now."""
    s.pending[done.name] -= 1
    out = [_batch(s, st, st.args(s, res)) for st in STAGES if done.name in st.after and not st.join and applies(s, st)]
    ready = [st for st in STAGES if st.join and st.name not in s.submitted and all(complete(s, a) for a in st.after)]
    return out + [_batch(s, st, st.args(s, None)) for st in ready]
