"""Flow `build-dataset`: scenes -> maps -> labels -> shards -> a published version.

Every task calls one `pipeline`/`storage` function and passes paths, never arrays. The scene's DAG is the table
in `flows/dag.py`; this module walks it for every scene at once over Dask (a LocalCluster, or the scheduler at
`scheduler`), one core per task, settles each task as it ends (`flows/watch.py` finds lost and late ones) and
publishes what was built. A killed build, run again, does only what is left (how each stage resumes: flows/dag.py).
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from pathlib import Path

import dask
from prefect import flow, get_run_logger
from prefect.artifacts import create_markdown_artifact, create_progress_artifact, update_progress_artifact
from prefect.settings import PREFECT_API_URL, temporary_settings
from prefect_dask import DaskTaskRunner

from flows import dag
from flows.config import check_build, deep_merge, jsonable, scene_configs, shard_config
from flows.dag import CACHE_DIR, SceneRun, stage_timeouts
from flows.presets import get as get_preset
from flows.report import build_markdown
from flows.watch import Watch
from pipeline.errors import InputError
from pipeline.scenes.mesh_sources import find_meshes, mesh_labels
from storage import leases
from storage.layout import code_version

GRACE_S = 30.0  # past a task's timeout: the driver gives up on it even if the worker cannot interrupt native code
START_TIMEOUT_S = 60.0  # a task on a worker that has not started by then never will
# One task per worker thread, none queued on a worker behind it: Dask blames every task a dying worker holds, so a
# task that crashes its worker would otherwise take the one queued behind it down too (4 deaths fail a task). Tasks
# here run for seconds, so the prefetch this gives up is worth nothing. Applies to the LocalCluster a build starts;
# an existing scheduler needs it in its own config.
# A LocalCluster closes a worker's nanny for good when the worker it restarts after a death has not registered within
# ``lost-worker-timeout`` (15 s by default): on a loaded machine a worker that imports torch, pycolmap and Mesa takes
# longer than that, and the build then ran on with fewer workers, or none (seen in CI). The nanny is left to restart it.
DASK_CONFIG = {"distributed.scheduler.worker-saturation": 1.0, "distributed.deploy.lost-worker-timeout": "1h"}


class BuildFailed(RuntimeError):
    """The build as a whole failed by its failure policy; ``report`` says which scenes and why."""

    def __init__(self, message: str, report: dict):
        super().__init__(message)
        self.report = report

    def __reduce__(self):
        return type(self), (str(self), self.report)


# ------------------------------------------------------------------------------------------ the driver
def _sources(scenes: int, first_seed: int, rooms: int, meshes: str | None, seeds: tuple[int, ...] = ()) -> list[tuple[str, dict]]:
    if meshes:
        found = find_meshes(meshes)
        return [(label, {"kind": "mesh", "path": str(p)}) for label, p in zip(mesh_labels(found), found, strict=True)]
    if not seeds and scenes < 1:
        raise InputError("scenes", f"must be >= 1, got {scenes}", "Ask for at least one procedural scene.")
    if len(set(seeds)) != len(seeds) or any(s < 0 for s in seeds):
        raise InputError("seeds", f"are {list(seeds)}", "List distinct seeds >= 0, e.g. 4,6,11.")
    return [(f"seed{s}", {"kind": "procedural", "seed": s, "rooms": rooms}) for s in (seeds or range(first_seed, first_seed + scenes))]


def _describe(source: dict) -> str:
    return source["path"] if source["kind"] == "mesh" else f"procedural seed {source['seed']}, {source['rooms']} rooms"


def _api_url() -> str:
    """The API this flow reports to, also when it is Prefect's temporary server (Dask workers must report there too)."""
    from prefect.settings import PREFECT_API_URL

    url = PREFECT_API_URL.value()
    if not url:
        from prefect.server.api.server import SubprocessASGIServer

        server = SubprocessASGIServer()  # the singleton this process already started
        server.start()
        url = server.api_url
    return url


def _runner(workers: int, scheduler: str | None) -> DaskTaskRunner:
    if scheduler:
        return DaskTaskRunner(address=scheduler)
    if workers < 1:
        raise InputError("workers", f"must be >= 1, got {workers}", "Use 1 or more Dask workers.")
    return DaskTaskRunner(cluster_kwargs={"n_workers": workers, "threads_per_worker": 1, "processes": True, "dashboard_address": None})


def _version_name(version: str | None, shards: list[str]) -> str:
    return version or "build-" + hashlib.sha256("\n".join(sorted(shards)).encode()).hexdigest()[:10]


def _publish(root: Path, name: str, shards: list[str], notes: str, config: dict, split: tuple, split_seed: int, splits: dict | None = None) -> bool:
    """Publish, or find the same version already published (a rerun after a crash past this point); True if found."""
    from storage.versions import list_versions, load_version, publish

    if name in list_versions(root):
        m = load_version(root, name)
        have = sorted(str((root / e["path"]).resolve()) for e in m["shards"])
        if have == sorted(str(Path(s).resolve()) for s in shards):
            return True
        raise InputError(name, "is already published with other shards; versions are immutable", "Pass a new `version` name.")
    publish(root, name, [Path(s) for s in shards], split=tuple(split), seed=split_seed, notes=notes, config=config, splits=splits)
    return False


def _fixed_splits(scenes: list[SceneRun], p: dict) -> dict | None:
    """The split the listed seeds or scene names fix (those in val / test, every other scene in train), or None when
    none is listed.

    A fixed split keeps a benchmark's held-out homes when training homes are added (a seeded split would reshuffle)."""
    seeds = tuple(p["val_seeds"]), tuple(p["test_seeds"])
    names = tuple(p.get("val_scenes") or ()), tuple(p.get("test_scenes") or ())
    if any(names) and any(seeds):
        raise InputError("val/test seeds and scenes", "are both given", "Hold scenes out either by seed or by name.")
    if not any(names) and not any(seeds):
        return None
    what, (val, test) = ("scenes", names) if any(names) else ("seeds", seeds)
    flags = f"val_{what}/test_{what}"
    if shared := sorted(set(val) & set(test)):
        raise InputError(flags, f"share {what} {shared}", f"List each held-out {what[:-1]} once.")
    if what == "seeds" and any("seed" not in s.source for s in scenes):
        raise InputError(flags, "split procedural scenes by seed; this build has meshes", "Use --split fractions for meshes.")
    keys = [s.name or s.label if what == "scenes" else s.source["seed"] for s in scenes]
    which = {**{v: "val" for v in val}, **{t: "test" for t in test}}
    if missing := sorted(set(which) - set(keys)):
        fix = f"List {what} of the build's scenes ({', '.join(map(str, sorted(keys)[:8]))}), or give --split fractions."
        raise InputError(flags, f"name {what} {missing} that this build does not build", fix)
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    for k, s in zip(keys, scenes, strict=True):
        splits[which.get(k, "train")].append(s.scene_id)
    return splits


def _scenes_to_build(p: dict, meshes: str | None, up: str, unit_scale: float, overrides: dict | None, rootp: Path, keep_work: bool) -> list[SceneRun]:
    """One SceneRun per source with its typed stage configs, shard config and stage timeouts (``p``: the filled build
    parameters)."""
    todo = [SceneRun(label, src) for label, src in _sources(p["scenes"], p["first_seed"], p["rooms"], meshes, tuple(p.get("seeds") or ()))]
    for i, s in enumerate(todo):
        seed = s.source.get("seed", 0)
        cfgs = scene_configs(seed, p["mapping_points"], p["waypoints"], list(p["sparsity"]), list(p["grid"]), up, unit_scale, overrides, p["paths"])
        s.map_cfg, s.label_cfg, s.path_cfg = cfgs
        s.config = shard_config(*cfgs)
        s.timeouts = stage_timeouts(*cfgs)
        s.name, s.label = s.label, f"{i:03d}-{s.label}"
        s.root, s.keep_work = rootp, keep_work
    return todo


class _Progress:
    """The build-progress artifact: units per scene (one per stage that every scene has, one per chunk)."""

    def __init__(self, todo: list[SceneRun], waypoints: int):
        self.todo, self.per_scene = todo, dag.FIXED_UNITS + len(dag.PER_CHUNK) * -(-waypoints // todo[0].label_cfg.chunk)
        self.id = create_progress_artifact(0.0, key="build-progress", description=f"build-dataset: {len(todo)} scenes")

    def tick(self, s: SceneRun, last: bool = False) -> None:
        s.units = self.per_scene if last else min(s.units + 1, self.per_scene - 1)
        update_progress_artifact(self.id, 100.0 * sum(x.units for x in self.todo) / (self.per_scene * len(self.todo)))

    def done(self) -> None:
        update_progress_artifact(self.id, 100.0)


def scenes_to_open(todo: list[SceneRun], limit: int) -> list[SceneRun]:
    """The scenes to start now, in order, so that at most ``limit`` started scenes are unfinished: the build works on a
    few homes at a time (one more than it has threads, so a scene in a one-task stage leaves no thread idle) and
    finishes them in order, instead of mapping every home before labelling any. A build stopped midway then holds whole
    homes (shards) for most of the work it did, not dozens of maps."""
    busy = sum(s.tasks > 0 and s.status == "pending" for s in todo)
    return [s for s in todo if s.tasks == 0 and s.status == "pending"][: max(0, limit - busy)]


def _run_dag(runner: DaskTaskRunner, todo: list[SceneRun], rootp: Path, progress: _Progress) -> None:
    """Walk every scene's DAG (flows/dag.py) and settle each task as it ends: a failed, lost or timed-out task fails
    its scene only."""
    log = get_run_logger()
    cache = rootp / CACHE_DIR
    jobs: dict = {}
    order = {id(s): i for i, s in enumerate(todo)}
    rank = {st.name: i for i, st in enumerate(dag.STAGES)}

    def submit(s: SceneRun, st: dag.Stage, kw: dict) -> None:
        t = st.task.with_options(result_storage=cache, refresh_cache=dag.refresh(s, st, kw)) if st.cached else st.task
        # The stage's timeout is enforced here, by the driver: Prefect's own (timeout_seconds) cannot interrupt a task
        # in a Dask worker thread and only warns, once per task.
        with dask.annotate(priority=-order[id(s)]):  # among the open scenes, the earliest's tasks first
            jobs[runner.submit(t, parameters=kw)] = (s, st, s.timeouts[st.name] + GRACE_S, kw)  # seconds once a worker has it
        s.tasks += 1

    def fail(s: SceneRun, st: dag.Stage, reason: str, kw: dict) -> None:
        if s.status != "failed":
            s.status, s.stage, s.reason = "failed", st.name, reason
            log.error("scene %s failed at %s: %s", s.label, st.name, reason)
            progress.tick(s, last=True)
        elif rank[st.name] < rank.get(s.stage, len(rank)):  # two stages that run side by side (map, waypoints) failed:
            s.stage, s.reason = st.name, reason  # the scene's failure is the earlier stage's, whichever ended first
        if "ran past its" in reason and (st.stopped or st.output):  # removed once the cluster is closed
            s.stopped.append((st.stopped or st.output)(kw))

    try:
        limit = sum(runner.client.nthreads().values()) + 1
    except Exception:  # no client to ask (the scheduler answers later or not at all): as for two threads
        limit = 3

    def fill() -> None:
        for s in scenes_to_open(todo, limit):
            for st, kws in dag.start(s):
                for kw in kws:
                    submit(s, st, kw)

    watch = Watch(runner, START_TIMEOUT_S, GRACE_S)
    while True:
        fill()  # a scene ended (or none started yet): open the next
        if not jobs:
            break
        fut = watch.next(jobs)
        s, st, _, kw = jobs.pop(fut)
        lost = watch.reason(fut, st.name, s.timeouts[st.name])
        if lost:
            fail(s, st, lost, kw)
            continue
        fut.wait()
        state, res = fut.state, fut.result(raise_on_failure=False)
        fut.wrapped_future.release()  # settled: a worker lost later must not make Dask recompute it
        if not state.is_completed():
            fail(s, st, str(res) if isinstance(res, Exception) else state.message, kw)
            continue
        if s.status == "failed":  # a sibling chunk failed already
            continue
        if state.name == "Cached":
            s.cached += 1
        elif st.cached:
            s.ran.add(st.name)
        for k, key in st.timings.items():
            s.seconds[k] = s.seconds.get(k, 0.0) + res.get(key, 0.0)
        go_on = st.keep(s, res)
        progress.tick(s, last=s.status in ("ok", "skipped"))
        for nxt, kws in dag.following(s, st, res) if go_on else ():
            for kw in kws:
                submit(s, nxt, kw)


def _report(todo: list[SceneRun], rootp: Path) -> dict:
    failed = [s for s in todo if s.status == "failed"]
    return {
        "root": str(rootp),
        "version": None,
        "scenes": len(todo),
        "ok": sum(s.status == "ok" for s in todo),
        "skipped": sum(s.status == "skipped" for s in todo),
        "failed": [{"scene": s.label, "source": _describe(s.source), "stage": s.stage, "reason": s.reason} for s in failed],
        "tasks": sum(s.tasks for s in todo),
        "cached_tasks": sum(s.cached for s in todo),
        "stage_seconds": {k: round(sum(s.seconds.get(k, 0.0) for s in todo), 2) for k in dag.TIMINGS},
        "per_scene": [
            {
                "scene": s.label,
                "status": s.status,
                "scene_id": s.scene_id,
                "shard": s.shard,
                "stage": s.stage,
                "reason": s.reason,
                "success_rate": s.labels.get("success_rate"),
                "upper_bound": s.labels.get("upper_bound"),
            }
            for s in todo
        ],  # fmt: skip
        "seconds": 0.0,
        "code_version": code_version(),
    }


def _drop_timed_out_outputs(todo: list[SceneRun]) -> None:
    """A stage stopped at its deadline may still have been run to its end by Dask (a rescheduled copy) before the
    cluster closed: its output is removed, so a rerun does it again instead of trusting it."""
    for s in todo:
        for out in s.stopped:
            shutil.rmtree(out, ignore_errors=True) if out.is_dir() else out.unlink(missing_ok=True)


def _publish_built(todo: list[SceneRun], rootp: Path, report: dict, version: str | None, params: dict) -> None:
    """Publish the built and skipped scenes as the version (unless the failure policy forbids it); fills ``report``."""
    from storage.versions import show

    ok, failed = [s for s in todo if s.status in ("ok", "skipped")], report["failed"]
    if not ok or (params["fail_if"] == "any-failed" and failed):
        return
    notes = "; ".join(f"failed {f['scene']} ({f['source']}) at {f['stage']}: {f['reason']}" for f in failed)
    name = _version_name(version, [s.shard for s in ok])
    splits = _fixed_splits(todo, params)
    if splits:  # a failed scene (in its report) leaves its split
        built = {s.scene_id for s in ok}
        splits = {k: [i for i in v if i in built] for k, v in splits.items()}
    config = json.loads(json.dumps(params, default=jsonable))
    existed = _publish(rootp, name, [s.shard for s in ok], notes, config, params["split"], params["split_seed"], splits)
    report["version"], report["dataset"] = name, show(rootp, name)
    get_run_logger().info("%s version %s: %d scenes", "found the same, already published" if existed else "published", name, len(ok))


@flow(name="build-dataset", log_prints=True)
def build_dataset(
    preset: str = "default",
    root: str | None = None,
    version: str | None = None,
    scenes: int | None = None,
    first_seed: int | None = None,
    seeds: tuple[int, ...] | None = None,
    rooms: int | None = None,
    meshes: str | None = None,
    up: str = "auto",
    unit_scale: float = 1.0,
    waypoints: int | None = None,
    mapping_points: int | None = None,
    sparsity: tuple[int, ...] | None = None,
    grid: tuple[int, int] | None = None,
    paths: int | None = None,
    overrides: dict | None = None,
    workers: int | None = None,
    scheduler: str | None = None,
    fail_if: str | None = None,
    keep_work: bool = False,
    split: tuple[float, float, float] | None = None,
    split_seed: int | None = None,
    val_seeds: tuple[int, ...] | None = None,
    test_seeds: tuple[int, ...] | None = None,
    val_scenes: tuple[str, ...] | None = None,
    test_scenes: tuple[str, ...] | None = None,
) -> dict:
    """Build shards for procedural scenes (`scenes` seeds from `first_seed`, or the listed `seeds`) or user `meshes` (folder or glob), publish `version`.

    Unset parameters (None) come from the named `preset` (flows/presets.py).
    `paths`: OMPL paths per scene whose every waypoint is labelled too (planning evaluation; 0 = none).
    `overrides` = {"map": {...}, "labels": {...}, "paths": {...}} over MapConfig / LabelConfig / pipeline.labelling.trajectories.PathConfig.
    `val_seeds`/`test_seeds`: procedural seeds held out as val / test, every other scene train (instead of `split`);
    `val_scenes`/`test_scenes` the same by scene name (a mesh's file stem).
    `fail_if`: all-failed (the default preset's: Failed only if no scene succeeded), any-failed (and then nothing is
    published; the benchmark presets'), never.
    """
    t0 = time.perf_counter()
    params = check_build({k: v for k, v in locals().items() if k != "t0"})
    p = params
    if (split is not None or split_seed is not None) and all(v is None for v in (val_seeds, test_seeds, val_scenes, test_scenes)):
        p["val_seeds"] = p["test_seeds"] = p["val_scenes"] = p["test_scenes"] = ()  # fractions asked for: held-out scenes give way
    rootp = Path(p["root"]).resolve()
    overrides = deep_merge(get_preset(preset).overrides, overrides or {})
    todo = _scenes_to_build(p, meshes, up, unit_scale, overrides, rootp, keep_work)
    _fixed_splits(todo, p)  # refuse a bad split before building anything
    where = f"scheduler {scheduler}" if scheduler else f"{p['workers']} local Dask workers"
    get_run_logger().info("building %d scenes into %s (%s)", len(todo), rootp, where)
    progress = _Progress(todo, p["waypoints"])
    with leases.hold(rootp, f"build {version or '(unnamed)'}"):  # `gc` keeps this build's shards until it has published
        with temporary_settings({PREFECT_API_URL: _api_url()}), dask.config.set(DASK_CONFIG), _runner(p["workers"], scheduler) as runner:
            _run_dag(runner, todo, rootp, progress)
        _drop_timed_out_outputs(todo)  # the cluster is closed: nothing runs any more
        report = _report(todo, rootp)
        _publish_built(todo, rootp, report, version, params)

    report["seconds"] = round(time.perf_counter() - t0, 1)
    create_markdown_artifact(build_markdown(report), key="build-summary", description="build-dataset summary")
    progress.done()
    (rootp / "builds").mkdir(parents=True, exist_ok=True)
    (rootp / "builds" / f"{time.strftime('%Y%m%dT%H%M%S')}-{report['version'] or 'unpublished'}.json").write_text(json.dumps(report, indent=1, default=str))
    ok, failed = [s for s in todo if s.status in ("ok", "skipped")], report["failed"]
    fail_if = p["fail_if"]
    if (not ok and fail_if != "never") or (failed and fail_if == "any-failed"):
        why = "; ".join(f"{f['scene']} at {f['stage']}: {f['reason']}" for f in failed)
        raise BuildFailed(f"{len(failed)} of {len(todo)} scenes failed: {why}", report)
    return report
