"""Flow `build-dataset`: scenes -> maps -> labels -> shards -> a published version.

Thin by design: every task calls one `pipeline`/`storage` function and passes paths, never arrays.
Resumable in two layers: a scene whose shard exists is skipped by its content address; inside an
unfinished scene every stage and localization chunk is a cached task (key = hashed inputs + code
version, results under <root>/.prefect-cache), so a killed build, run again, does only what is left.
Scenes fan out over Dask (a LocalCluster, or the scheduler at `scheduler`), one core per task.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import dask
from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_progress_artifact, update_progress_artifact
from prefect.settings import PREFECT_API_URL, temporary_settings
from prefect_dask import DaskTaskRunner

from flows.config import check_build, deep_merge, jsonable, scene_configs, shard_config
from flows.presets import get as get_preset
from flows.report import build_markdown
from pipeline.contract import PATHS_DIR, VIEWPOINTS_DIR, chunk_name
from pipeline.errors import InputError, StageFailed
from pipeline.mesh_sources import find_meshes, mesh_labels
from storage import leases
from storage.layout import code_version

GRACE_S = 30.0  # past a task's timeout: the driver gives up on it even if the worker cannot interrupt native code
START_TIMEOUT_S = 60.0  # a task on a worker that has not started by then never will
CACHE_DIR = ".prefect-cache"
# One task per worker thread, none queued on a worker behind it: Dask blames every task a dying worker holds, so a
# task that crashes its worker would otherwise take the one queued behind it down too (4 deaths fail a task). Tasks
# here run for seconds, so the prefetch this gives up is worth nothing. Applies to the LocalCluster a build starts;
# an existing scheduler needs it in its own config.
DASK_CONFIG = {"distributed.scheduler.worker-saturation": 1.0}
STAGE_OUTPUT = {"map": "map/summary.json", "plan": "labels/waypoints.parquet", "paths": "labels/paths/waypoints.parquet", "finish": "labels/summary.json"}


class BuildFailed(RuntimeError):
    """The build as a whole failed by its failure policy; ``report`` says which scenes and why."""

    def __init__(self, message: str, report: dict):
        super().__init__(message)
        self.report = report

    def __reduce__(self):
        return type(self), (str(self), self.report)


# ------------------------------------------------------------------------------------------------ tasks
_CODE: list[str] = []


def stage_code_hash() -> str:
    """The code a cached result depends on: the stages' sources, pipeline/ and the shard writer (a commit that
    touches only docs, tests, flows, the model or the readers keeps the cache)."""
    if not _CODE:
        h = hashlib.sha256()
        top = Path(__file__).resolve().parent.parent
        for f in [*sorted((top / "pipeline").glob("*.py")), top / "storage" / "layout.py", top / "storage" / "shards.py"]:
            h.update(f.name.encode() + f.read_bytes())
        _CODE.append(h.hexdigest()[:16])
    return _CODE[0]


def _cache_key(context, parameters: dict) -> str:
    """Hashed (a '/' in a key breaks result storage): the task, its inputs except the run label, the stage code."""
    inputs = {k: v for k, v in parameters.items() if k != "label"}
    blob = json.dumps([context.task.name, inputs, stage_code_hash()], sort_keys=True, default=jsonable)
    return f"{context.task.name}-{hashlib.sha256(blob.encode()).hexdigest()[:32]}"


def _transient(task, task_run, state) -> bool:
    """Retry only what may pass on a second try: bad input and failed quality gates are final."""
    return not isinstance(state.data, (InputError, StageFailed))


_cached = dict(cache_key_fn=_cache_key, persist_result=True, retries=1, retry_delay_seconds=2, retry_condition_fn=_transient)


@task(name="prepare-scene", task_run_name="prepare-{label}", retries=1, retry_condition_fn=_transient)
def prepare_scene(label: str, source: dict, root: str) -> dict:
    """A procedural scene is generated into <root>/sources (deterministic bytes); a mesh is used where it is."""
    from storage.shards import scene_id_of

    if source["kind"] == "procedural":
        from pipeline import scenegen

        path = Path(root) / "sources" / "procedural" / f"rooms{source['rooms']}-seed{source['seed']:04d}.glb"
        if not path.exists():
            tmp = path.with_suffix(".tmp.glb")
            scenegen.main(scenegen.SceneConfig(seed=source["seed"], rooms=source["rooms"]), tmp)
            tmp.replace(path)
            tmp.with_suffix(".json").replace(path.with_suffix(".json"))
    else:
        path = Path(source["path"])
        if not path.is_file():
            raise InputError(path, "is not a readable file", "Check the mesh path or glob.")
    return {"path": str(path), "scene_id": scene_id_of(path)}


@task(name="build-map", task_run_name="map-{label}", **_cached)
def build_map(label: str, scene_path: str, scene_id: str, out: str, cfg) -> dict:
    import pycolmap

    from pipeline import mapping

    pycolmap.logging.minloglevel = 2
    s = mapping.main(Path(scene_path), Path(out), cfg)
    get_run_logger().info("%s: %d/%d registered, align median %.1f mm, %.0f s", label, s.registered, s.images, 1000 * s.align_median_m, s.seconds)
    return {"registered": s.registered, "images": s.images, "landmarks": s.landmarks, "align_median_m": s.align_median_m, "seconds": s.seconds}


@task(name="plan-labels", task_run_name="plan-{label}", **_cached)
def plan_labels(label: str, scene_path: str, map_dir: str, out: str, cfg) -> dict:
    from pipeline import labels

    t0 = time.perf_counter()
    map_dirs = labels.plan(Path(scene_path), Path(map_dir), Path(out), cfg)
    return {"map_dirs": map_dirs, "chunks": labels.chunk_ids(Path(out), cfg), "seconds": time.perf_counter() - t0}


@task(name="plan-paths", task_run_name="paths-{label}", **_cached)
def plan_paths(label: str, scene_path: str, map_dir: str, out: str, cfg, path_cfg) -> dict:
    from pipeline import labels

    chunks = labels.plan_paths(Path(scene_path), Path(map_dir), Path(out), cfg, path_cfg)
    report = json.loads((Path(out) / "paths.json").read_text())
    get_run_logger().info("%s: paths %s", label, ", ".join(f"{p['length_m']} m" if "length_m" in p else p["failed"] for p in report["paths"]))
    return {"chunks": chunks}


@task(name="label-chunk", task_run_name="label-{label}", **_cached)
def label_chunk(label: str, scene_path: str, map_dirs: dict, out: str, chunk_id: int, cfg) -> dict:
    from pipeline import labels

    return labels.label_chunk(Path(scene_path), map_dirs, Path(out), chunk_id, cfg)


@task(name="finish-labels", task_run_name="finish-{label}", **_cached)
def finish_labels(label: str, scene_path: str, map_dirs: dict, out: str, cfg, paths_out: str = "") -> dict:
    from pipeline import labels
    from pipeline.contract import HEADLINE

    if paths_out:
        labels.finish(Path(scene_path), map_dirs, Path(paths_out), cfg)
    s = labels.finish(Path(scene_path), map_dirs, Path(out), cfg)
    get_run_logger().info("%s: %d waypoints, success %.1f %% at %s", label, s["waypoints"], 100 * s["success_rate"][HEADLINE], HEADLINE)
    return s


@task(name="write-shard", task_run_name="shard-{label}", retries=1, retry_condition_fn=_transient)
def write_shard(label: str, root: str, scene_path: str, map_dir: str, labels_dir: str, config: dict) -> str:
    from storage.shards import write_shard as write

    return str(write(Path(root), Path(scene_path), Path(map_dir), Path(labels_dir), config))


def stage_timeouts(map_cfg, label_cfg, path_cfg=None) -> dict[str, float]:
    """Seconds each stage may take, from its expected cost with a wide margin (here: incremental SfM on a tiled
    240-image home took 1.6 s per image, triangulation 0.1 s; labels ~0.05 s per view and map level)."""
    images = map_cfg.capture.points * map_cfg.capture.yaw_steps
    levels = len(label_cfg.sparsity) + (0 not in label_cfg.sparsity)
    views = label_cfg.chunk * len(label_cfg.rolls) * label_cfg.grid.rows * label_cfg.grid.cols
    return {
        "prepare": 600.0,
        "map": 300.0 + 5.0 * images,
        "plan": 300.0 + 120.0 * levels,
        "paths": 300.0 + 3.0 * path_cfg.time_s * path_cfg.paths if path_cfg else 300.0,
        "chunk": 120.0 + 1.0 * views * levels,
        "finish": 300.0,
        "shard": 600.0,
    }


def _scheduler_view(dask_scheduler, keys: list) -> dict:
    """Runs on the Dask scheduler: how many times each task's worker vanished under it, which tasks a worker holds
    (processing), and the threads left."""
    tasks = dask_scheduler.tasks
    running = [k for k in keys if k in tasks and tasks[k].state in ("processing", "memory", "erred")]
    idle = sum(max(0, ws.nthreads - len(ws.processing)) for ws in dask_scheduler.workers.values())
    suspicious = {k: (tasks[k].suspicious if k in tasks else 0) for k in keys}
    # queued (on no worker) while every thread runs something else: waiting its turn, whatever happened to it before
    busy = not idle and any(ws.processing for ws in dask_scheduler.workers.values())
    waiting = [k for k in keys if k in tasks and tasks[k].processing_on is None and busy]
    return {"suspicious": suspicious, "running": running, "nthreads": dask_scheduler.total_nthreads, "waiting": waiting}


def _worker_of(dask_scheduler, key: str) -> dict:
    """Runs on the Dask scheduler: the worker that runs task ``key`` (None when none does) and the other tasks it holds."""
    ts = dask_scheduler.tasks.get(key)
    ws = ts.processing_on if ts is not None else None
    if ws is None:
        return {"worker": None, "others": []}
    return {"worker": ws.address, "others": [t.key for t in ws.processing if t.key != key]}


def _has_started(fut) -> bool:
    try:
        return fut.state.name not in ("Pending", "Scheduled")
    except Exception:  # the engine on the worker has not even created the task run
        return False


def _signal_name(n: int) -> str:
    import signal

    try:
        return signal.Signals(n).name
    except ValueError:
        return "unknown"


class _Watch:
    """Finds the next job to handle without trusting Prefect states alone.

    A task that a Dask worker cannot even deserialize (say, its module does not import there) kills that
    worker's connection before Prefect hears of the task: Dask requeues it as "suspicious", its Prefect state
    stays Pending forever, and with no worker left nothing ever errs. So a job that Dask saw lose its worker,
    or that waits on a cluster with no worker, and has not started within START_TIMEOUT_S is settled as lost;
    every job is settled when it runs past its timeout, counted from when a worker took it (a job queued behind
    hundreds of others is not late; without a Dask client to ask, from its submission).
    """

    def __init__(self, runner, start_timeout_s: float):
        self.client = getattr(runner, "client", None)
        self.start_timeout_s = start_timeout_s
        self.since: dict = {}  # future -> when it was first seen suspicious or workerless
        self.started: set = set()
        self.lost: dict = {}  # future -> reason
        self.began: dict = {}  # future -> when a worker took it
        self.excused: dict = {}  # task key -> worker losses this watch caused itself (it killed a timed-out task's worker under them)
        self._checked = 0.0

    def _check_starts(self, jobs: dict) -> None:
        if self.client is None:
            return
        now = time.monotonic()
        self._checked = now
        keys = {fut.wrapped_future.key: fut for fut in jobs if fut not in self.started or fut not in self.began}
        try:
            view = self.client.run_on_scheduler(_scheduler_view, keys=list(keys))
        except Exception:  # the scheduler is gone: the futures will say so
            return
        for key in view["running"]:
            self.began.setdefault(keys[key], now)
        for key, fut in keys.items():
            if fut in self.started:
                continue
            susp = view["suspicious"].get(key, 0) - self.excused.get(key, 0)
            if not susp and view["nthreads"] > 0:
                self.since.pop(fut, None)
                continue
            if key in view["waiting"]:  # requeued after its worker died, behind busy workers: not lost
                self.since[fut] = now
                continue
            waited = now - self.since.setdefault(fut, now)
            if waited > self.start_timeout_s:
                if _has_started(fut):
                    self.started.add(fut)
                elif susp:
                    self.lost[fut] = (
                        f"task could not start on a Dask worker: the worker it was sent to dropped out ({susp}x) and it never started in"
                        f" {waited:.0f} s (a worker that cannot deserialize a task, e.g. a module it cannot import,"
                        f" does this; see the worker's log; {self.deaths()})"
                    )
                else:
                    self.lost[fut] = f"task could not start: no Dask worker left to run it for {waited:.0f} s (see the workers' logs)"

    def next(self, jobs: dict, poll_s: float = 0.2):
        while True:
            now = time.monotonic()
            for fut, job in jobs.items():
                began = self.began.setdefault(fut, now) if self.client is None else self.began.get(fut, float("inf"))
                if fut.wrapped_future.done() or now > began + job[2] or fut in self.lost:
                    return fut
            if now - self._checked > 2.0:
                self._check_starts(jobs)
            time.sleep(poll_s)

    def reason(self, fut, stage: str, timeout_s: float) -> str | None:
        """Why a job ended without a Prefect state to read: it never started, erred in Dask, or ran past its deadline."""
        w = fut.wrapped_future
        if fut in self.lost:
            w.cancel()
            return f"{stage} {self.lost.pop(fut)}"
        if not w.done():
            stopped = self._stop(fut)
            return f"{stage} ran past its {timeout_s:.0f} s timeout (+{GRACE_S:.0f} s grace); {stopped}"
        if w.status == "error":
            exc = w.exception()
            if type(exc).__name__ == "KilledWorker":
                return f"{stage}: every Dask worker that ran it died (Dask retried it on others; {self.deaths()}); {exc}"
            return f"{stage} task failed in Dask before Prefect could record it ({type(exc).__name__}: {exc})"
        return None

    def deaths(self, wait_s: float = 10.0) -> str:
        """How the cluster's workers died, as their nannies logged it (a signal names a crash in native code). A nanny
        is reachable only while its worker is registered, so a worker being restarted is waited for a little."""
        if self.client is None:
            return "no Dask client to ask how"
        deadline = time.monotonic() + wait_s
        while True:
            try:
                logs = self.client.get_worker_logs(n=200, nanny=True)
            except Exception:  # noqa: BLE001 - a cluster without nannies, or gone
                return "the nannies' logs could not be read"
            lines = [m for entries in logs.values() for _, m in entries if "Worker process" in m and ("signal" in m or "exited" in m)]
            if lines or time.monotonic() > deadline:
                break
            time.sleep(1.0)
        if not lines:
            return "no nanny logged a worker death"
        sig = {int(m.rsplit(" ", 1)[-1]) for m in lines if "killed by signal" in m and m.rsplit(" ", 1)[-1].isdigit()}
        names = ", ".join(f"{n} = {_signal_name(n)}" for n in sorted(sig))
        last = lines[0].split(" - ")[-1]  # newest first
        return f"{len(lines)} worker deaths logged, the last: {last!r}" + (f" (signal {names})" if names else "")

    def _stop(self, fut) -> str:
        """Cancel a job past its deadline and end the work itself: a Dask worker cannot interrupt a running task (native
        code least of all, and a graceful restart waits for it), so the worker process that runs it is killed and its
        nanny starts a new one (the build removes the stage's output once the cluster is closed). Says what was done."""
        w = fut.wrapped_future
        where = {"worker": None, "others": []}
        if self.client is not None:
            try:
                where = self.client.run_on_scheduler(_worker_of, key=w.key)
            except Exception:  # the scheduler is gone: so is the work
                pass
        w.cancel()
        if not where["worker"]:
            return "the task was cancelled"
        for k in where["others"]:  # their worker vanishes under them by our hand: not a sign they cannot start
            self.excused[k] = self.excused.get(k, 0) + 1
        try:  # a graceful restart would wait for the running task to finish (it joins the worker's threads): kill it
            pids = self.client.run(_pid_and_host, workers=[where["worker"]])
            pid, host = pids[where["worker"]]
        except Exception as e:  # noqa: BLE001 - said in the reason
            return f"the task was cancelled, but its worker {where['worker']} could not be reached ({type(e).__name__}): it may still run"
        if (pid, host) == _pid_and_host():
            return f"the task was cancelled, but its worker {where['worker']} runs in this process: it may still run"
        try:
            self.client.run(_kill_self, workers=[where["worker"]], wait=False)
        except Exception:  # noqa: BLE001 - the worker died while answering: as intended
            pass
        return f"the task was cancelled and its worker {where['worker']} killed to stop it (its nanny starts a new one)"


def _pid_and_host() -> tuple[int, str]:
    import os
    import socket

    return os.getpid(), socket.gethostname()


def _kill_self() -> None:
    """Runs on a worker: SIGKILL its own process (nothing to wait for, no thread to join)."""
    import os
    import signal

    os.kill(os.getpid(), signal.SIGKILL)


# ------------------------------------------------------------------------------------------ the driver
@dataclass
class _Scene:
    label: str
    source: dict
    path: str = ""
    scene_id: str = ""
    config: dict = field(default_factory=dict)
    map_cfg: object = None
    label_cfg: object = None
    path_cfg: object = None
    timeouts: dict = field(default_factory=dict)
    work: Path | None = None
    status: str = "pending"  # pending | ok | skipped | failed
    stage: str = ""
    name: str = ""  # the source's own name (a mesh's file stem, seedN), which held-out scenes are listed by
    reason: str = ""
    shard: str = ""
    plan: dict = field(default_factory=dict)
    chunks_left: int = 0
    ran: set = field(default_factory=set)  # stages that ran (not cached): what follows them must not reuse a cache
    units: int = 0  # progress units done
    cached: int = 0
    tasks: int = 0
    seconds: dict = field(default_factory=dict)
    labels: dict = field(default_factory=dict)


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


def _fixed_splits(scenes: list[_Scene], p: dict) -> dict | None:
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


def _scenes_to_build(p: dict, meshes: str | None, up: str, unit_scale: float, overrides: dict | None) -> list[_Scene]:
    """One _Scene per source with its typed stage configs, shard config and stage timeouts (``p``: the filled build
    parameters)."""
    todo = [_Scene(label, src) for label, src in _sources(p["scenes"], p["first_seed"], p["rooms"], meshes, tuple(p.get("seeds") or ()))]
    for i, s in enumerate(todo):
        seed = s.source.get("seed", 0)
        cfgs = scene_configs(seed, p["mapping_points"], p["waypoints"], list(p["sparsity"]), list(p["grid"]), up, unit_scale, overrides, p["paths"])
        s.map_cfg, s.label_cfg, s.path_cfg = cfgs
        s.config = shard_config(*cfgs)
        s.timeouts = stage_timeouts(*cfgs)
        s.name, s.label = s.label, f"{i:03d}-{s.label}"
    return todo


class _Progress:
    """The build-progress artifact: units per scene (prepare, map, plan, chunks, finish, shard)."""

    def __init__(self, todo: list[_Scene], waypoints: int):
        self.todo, self.per_scene = todo, 5 + -(-waypoints // todo[0].label_cfg.chunk)
        self.id = create_progress_artifact(0.0, key="build-progress", description=f"build-dataset: {len(todo)} scenes")

    def tick(self, s: _Scene, last: bool = False) -> None:
        s.units = self.per_scene if last else min(s.units + 1, self.per_scene - 1)
        update_progress_artifact(self.id, 100.0 * sum(x.units for x in self.todo) / (self.per_scene * len(self.todo)))

    def done(self) -> None:
        update_progress_artifact(self.id, 100.0)


def _next_stages(s: _Scene, stage: str, res, rootp: Path, keep_work: bool) -> list[tuple[str, object, dict]]:
    """The scene's DAG, prepare -> map -> plan -> chunk x N -> finish -> shard, with paths -> chunk x M beside the
    chunks when the scene has paths: what to submit once ``stage`` returned ``res``."""
    log = get_run_logger()
    labels_dir = str(s.work / "labels") if s.work else ""
    paths_dir = str(s.work / "labels" / PATHS_DIR) if s.work and s.path_cfg.paths else ""
    if stage == "prepare":
        from storage.shards import existing_shard, shard_id_of

        s.path, s.scene_id = res["path"], res["scene_id"]
        s.work = rootp / "work" / f"{s.scene_id}-{shard_id_of(s.scene_id, s.config)}"  # the shard it becomes
        found = existing_shard(rootp, s.scene_id, s.config)
        if found:
            s.status, s.shard = "skipped", str(found)
            log.info("scene %s: shard exists (%s), skipped", s.label, found.name)
            return []
        return [("map", build_map, dict(label=s.label, scene_path=s.path, scene_id=s.scene_id, out=str(s.work / "map"), cfg=s.map_cfg))]
    if stage == "map":
        s.seconds["map"] = res["seconds"]
        return [("plan", plan_labels, dict(label=s.label, scene_path=s.path, map_dir=str(s.work / "map"), out=labels_dir, cfg=s.label_cfg))]
    if stage == "plan":
        s.plan, s.chunks_left, s.seconds["plan"] = res, len(res["chunks"]) + bool(paths_dir), res["seconds"]
        common = dict(scene_path=s.path, map_dirs=res["map_dirs"], out=labels_dir, cfg=s.label_cfg)
        out = [("chunk", label_chunk, dict(label=f"{s.label}-{c}", chunk_id=c, **common)) for c in res["chunks"]]
        if paths_dir:  # counted as one pending chunk until its own chunks are known
            kw = dict(label=s.label, scene_path=s.path, map_dir=str(s.work / "map"), out=paths_dir, cfg=s.label_cfg, path_cfg=s.path_cfg)
            out.append(("paths", plan_paths, kw))
        return out
    if stage == "paths":
        s.chunks_left += len(res["chunks"])
        common = dict(scene_path=s.path, map_dirs=s.plan["map_dirs"], out=paths_dir, cfg=s.label_cfg)
        following = [("chunk", label_chunk, dict(label=f"{s.label}-path-{c}", chunk_id=c, **common)) for c in res["chunks"]]
        stage = "chunk"  # the paths stage itself was the pending one
    else:
        following = []
    if stage == "chunk":
        s.chunks_left -= 1
        for k in ("render", "extract", "match", "pnp"):
            s.seconds[k] = s.seconds.get(k, 0.0) + res.get(k, 0.0)
        if s.chunks_left:
            return following
        finish = dict(label=s.label, scene_path=s.path, map_dirs=s.plan["map_dirs"], out=labels_dir, cfg=s.label_cfg, paths_out=paths_dir)
        return [*following, ("finish", finish_labels, finish)]
    if stage == "finish":
        s.labels = res
        args = dict(label=s.label, root=str(rootp), scene_path=s.path, map_dir=str(s.work / "map"), labels_dir=labels_dir, config=s.config)
        return [("shard", write_shard, args)]
    if stage == "shard":
        s.status, s.shard = "ok", res
        if not keep_work:
            shutil.rmtree(s.work, ignore_errors=True)
        log.info("scene %s: shard %s written", s.label, Path(res).name)
    return []


def _run_dag(runner: DaskTaskRunner, todo: list[_Scene], rootp: Path, keep_work: bool, progress: _Progress) -> None:
    """Submit every scene's DAG and settle each task as it ends: a failed, lost or timed-out task fails its scene only."""
    log = get_run_logger()
    cache = rootp / CACHE_DIR
    jobs: dict = {}

    def submit(s: _Scene, stage: str, t, kw: dict) -> None:
        refresh = bool(s.ran) or (stage in STAGE_OUTPUT and not (s.work / STAGE_OUTPUT[stage]).exists())
        if stage == "chunk":
            refresh = bool(s.ran - {"chunk", "paths"}) or not (Path(kw["out"]) / VIEWPOINTS_DIR / chunk_name(kw["chunk_id"])).exists()
        if t is not prepare_scene and t is not write_shard:
            t = t.with_options(result_storage=cache, refresh_cache=refresh)
        # The stage's timeout is enforced here, by the driver: Prefect's own (timeout_seconds) cannot interrupt a task
        # in a Dask worker thread and only warns, once per task.
        jobs[runner.submit(t, parameters=kw)] = (s, stage, s.timeouts[stage] + GRACE_S)  # seconds once a worker has it
        s.tasks += 1

    def fail(s: _Scene, stage: str, reason: str) -> None:
        if s.status != "failed":
            s.status, s.stage, s.reason = "failed", stage, reason
            log.error("scene %s failed at %s: %s", s.label, stage, reason)
            progress.tick(s, last=True)

    for s in todo:
        submit(s, "prepare", prepare_scene, dict(label=s.label, source=s.source, root=str(rootp)))
    watch = _Watch(runner, START_TIMEOUT_S)
    while jobs:
        fut = watch.next(jobs)
        s, stage, _ = jobs.pop(fut)
        lost = watch.reason(fut, stage, s.timeouts[stage])
        if lost:
            fail(s, stage, lost)
            continue
        fut.wait()
        state, res = fut.state, fut.result(raise_on_failure=False)
        fut.wrapped_future.release()  # settled: a worker lost later must not make Dask recompute it
        if not state.is_completed():
            fail(s, stage, str(res) if isinstance(res, Exception) else state.message)
            continue
        if s.status == "failed":  # a sibling chunk failed already
            continue
        if state.name == "Cached":
            s.cached += 1
        elif stage not in ("prepare", "shard"):
            s.ran.add(stage)
        following = _next_stages(s, stage, res, rootp, keep_work)
        progress.tick(s, last=stage == "shard" or s.status == "skipped")
        for next_stage, t, kw in following:
            submit(s, next_stage, t, kw)


def _report(todo: list[_Scene], rootp: Path) -> dict:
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
        "stage_seconds": {k: round(sum(s.seconds.get(k, 0.0) for s in todo), 2) for k in ("map", "plan", "render", "extract", "match", "pnp")},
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


def _drop_timed_out_outputs(todo: list[_Scene]) -> None:
    """A stage stopped at its deadline may still have been run to its end by Dask (a rescheduled copy) before the
    cluster closed: its output is removed, so a rerun does it again instead of trusting it."""
    for s in todo:
        if s.status == "failed" and s.work is not None and "ran past its" in s.reason and s.stage in STAGE_OUTPUT:
            out = s.work / STAGE_OUTPUT[s.stage]
            if s.stage == "map":
                shutil.rmtree(out.parent, ignore_errors=True)
            else:
                out.unlink(missing_ok=True)


def _publish_built(todo: list[_Scene], rootp: Path, report: dict, version: str | None, params: dict) -> None:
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
    `overrides` = {"map": {...}, "labels": {...}, "paths": {...}} over MapConfig / LabelConfig / pipeline.paths.PathConfig.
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
    todo = _scenes_to_build(p, meshes, up, unit_scale, overrides)
    _fixed_splits(todo, p)  # refuse a bad split before building anything
    where = f"scheduler {scheduler}" if scheduler else f"{p['workers']} local Dask workers"
    get_run_logger().info("building %d scenes into %s (%s)", len(todo), rootp, where)
    progress = _Progress(todo, p["waypoints"])
    with leases.hold(rootp, f"build {version or '(unnamed)'}"):  # `gc` keeps this build's shards until it has published
        with temporary_settings({PREFECT_API_URL: _api_url()}), dask.config.set(DASK_CONFIG), _runner(p["workers"], scheduler) as runner:
            _run_dag(runner, todo, rootp, keep_work, progress)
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
