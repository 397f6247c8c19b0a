"""LWL trained on a version, as its reference trains it (model.methods.baselines.train_lwl), at each threshold of
LWL_LABELS, and cached by what its weights depend on."""

from __future__ import annotations

import hashlib
import json
import logging
import os
import time
from collections.abc import Callable
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import torch

from model import provenance
from pipeline.atomic import TMP_MARK
from pipeline.contract import HEADLINE_THRESHOLD, success, threshold_key
from pipeline.errors import InputError
from pipeline.geometry import Intrinsics
from pipeline.procs import alive

from . import baselines as B
from . import levels as methods  # FitData, shared_map: the name kept, as LWL's cache key hashes these functions' source

log = logging.getLogger(__name__)
LWL_LABELS = {"lwl": B.LWL_THRESHOLD, "lwl_0.25m2deg": HEADLINE_THRESHOLD}  # LWL at its reference's threshold, and at ours


def lwl_views(data: methods.FitData, split: str, into: Path | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, Intrinsics | None]:
    """LWL's inputs for every view of a split at every evaluated level, cell-major per waypoint, and each view's
    errors (t, r): one feature pass serves both LWL variants and the val selection that picks their epochs. Two reads
    of the split: the first counts the views, so the second fills one array in place (at 40 homes it is 13 GB, and a
    list of pieces concatenated at the end held it twice). ``into``: the array is a file there, mapped (.npy), so the
    kernel's page cache holds it, not the process: another job's memory pushes pages out instead of killing this."""
    t, r, K = [], [], None
    for L in data.levels_of(split):
        K = L.K
        t += [e.reshape(-1) for e in L.t_err]
        r += [e.reshape(-1) for e in L.r_err]
    shape = (sum(len(e) for e in t), 5 * B.LWL_BINS**2)
    X = np.empty(shape, np.float32) if into is None or not shape[0] else np.lib.format.open_memmap(into, "w+", np.float32, shape)
    at = 0
    for L in data.levels_of(split):
        for w in range(len(L.waypoints)):
            f = B.view_features(L.xyz, L.waypoints[w], L.grid, L.K)
            X[at : at + len(f)] = f
            at += len(f)
    if at != len(X):
        raise RuntimeError(f"split {split!r} read {at} views the second time, {len(X)} the first: its shards changed while LWL read them")
    if not t:
        return X, np.zeros((0, 0)), np.zeros((0, 0)), K
    return X, np.stack(t), np.stack(r), K


def cache_key(data: methods.FitData) -> str:
    """What LWL's weights depend on: its code, its settings and the content of the shards it trains and stops on
    (their ids and _SUCCESS.json hashes), so a rebuilt map under the same version name, or changed code, trains it
    again."""
    m = data.manifest
    used = set(m["splits"].get(data.train_split, [])) | set(m["splits"].get(data.val_split, []))
    shards = sorted((e["scene_id"], e["shard_id"], e["success_sha256"]) for e in m["shards"] if e["scene_id"] in used)
    splits = {k: sorted(m["splits"].get(k, [])) for k in (data.train_split, data.val_split)}
    code = provenance.code_sha256(B, lwl_views, train, _train_on, methods.shared_map)
    key = [code, shards, splits, list(data.levels), data.lwl_epochs, data.max_reproj_error_px, data.seed, LWL_LABELS]
    return hashlib.sha256(json.dumps(key, default=list).encode()).hexdigest()[:16]


def cache_dir(root: Path) -> Path:
    """Where LWL's weights are cached: under the dataset root, or, where that cannot be written (a dataset shared
    read-only), under the user's cache folder ($XDG_CACHE_HOME, else ~/.cache, then actloc/lwl). The key names the
    shards' content and LWL's code, not the root, so one folder serves every root."""
    d = Path(root) / "cache" / "lwl"
    if _writable(d):
        return d
    home = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "actloc" / "lwl"
    log.info("%s cannot be written: LWL's cache is %s", d, home)
    home.mkdir(parents=True, exist_ok=True)
    return home


def _writable(d: Path) -> bool:
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError:
        return False
    return os.access(d, os.W_OK)  # False on a read-only file system, for root too


def spill_path(root: Path, pid: int) -> Path:
    """The mapped features file of the LWL training in process ``pid`` (a temporary name)."""
    return cache_dir(root) / f"{TMP_MARK}{pid}-features.npy"


def drop_stale_spills(root: Path) -> None:
    """Remove the features files of trainings whose process is gone (killed: up to 13 GB each)."""
    for f in cache_dir(root).glob(f"{TMP_MARK}*-features.npy"):
        pid = f.name.removeprefix(TMP_MARK).split("-")[0]
        if pid.isdigit() and not alive(int(pid)):
            f.unlink(missing_ok=True)


def partial_path(cache: Path, variant: str) -> Path:
    """Where a variant's unfinished training keeps its state."""
    return cache.with_name(f"{cache.stem}.{variant}.partial.pt")


@contextmanager
def training_threads():
    """Torch threads for LWL's training, restored after: every core of this process's affinity for its big matrix
    products (scoring runs one view at a time, on one), unless OMP_NUM_THREADS says otherwise: on a busy machine two
    threads on contended cores wait on each other (an epoch at 20 homes: ~13 min on two such threads, 1.3 on one).
    Outside the code LWL's cache key hashes: the thread count sets none of its training's settings."""
    threads = torch.get_num_threads()
    asked = os.environ.get("OMP_NUM_THREADS", "")
    torch.set_num_threads(int(asked) if asked.isdigit() and int(asked) > 0 else max(threads, len(os.sched_getaffinity(0))))
    try:
        yield
    finally:
        torch.set_num_threads(threads)


def lwl_models(bins: int, states: dict[str, dict]) -> dict[str, B.LWL]:
    """Each variant's MLP from its state dict (a cache's, or a fitted-baselines file's), ready to score."""
    models = {}
    for name, state in states.items():
        models[name] = B.LWL(int(bins))
        models[name].load_state_dict(state)  # copies into the float32 parameters whatever the stored dtype
        models[name].eval()
    return models


def train_lwl_on(data: methods.FitData) -> tuple[dict[str, B.LWL], dict]:
    """LWL at each threshold of LWL_LABELS; kept under <root>/cache/lwl/ (``cache_dir``) by ``cache_key``, so the selection and
    planning evaluations (and the next night's) train it once; a training killed on the way resumes from its last
    epoch (``<key>.<variant>.partial.pt`` beside the cache, removed once the cache is written)."""
    from pipeline.atomic import write_with

    key = cache_key(data)
    shipped = Path(data.root) / "cache" / "lwl" / f"{key}.pt"  # read where it is, even on a read-only root
    cache = shipped if shipped.exists() else cache_dir(Path(data.root)) / f"{key}.pt"
    if cache.exists():
        saved = torch.load(cache, weights_only=False)
        return lwl_models(saved["bins"], saved["models"]), saved["info"] | {"cached": True}
    cache.parent.mkdir(parents=True, exist_ok=True)
    drop_stale_spills(Path(data.root))
    with training_threads():
        models, info = train(data, partial=lambda name: partial_path(cache, name))
    info["cache_key"] = cache.stem
    saved = {"models": {k: m.state_dict() for k, m in models.items()}, "bins": B.LWL_BINS, "info": info}
    write_with(cache, lambda f: torch.save(saved, f))
    for name in models:
        partial_path(cache, name).unlink(missing_ok=True)
    return models, info


# The docstring below names model/methods/baselines.py by its old module name on purpose: LWL's cache key hashes this
# function's source, so a reworded docstring would retrain LWL (43 min on catalog14) for no change in what it computes
def train(data: methods.FitData, partial: Callable[[str], Path] | None = None) -> tuple[dict[str, B.LWL], dict]:
    """Both variants; ``partial(name)``: the file each one's training resumes from (model.baselines.train_lwl)."""
    t0 = time.perf_counter()
    spill = spill_path(Path(data.root), os.getpid())
    try:
        X, t, r, K = lwl_views(data, data.train_split, into=spill)
        return _train_on(data, X, t, r, K, partial, t0)
    finally:
        spill.unlink(missing_ok=True)  # the mapping stays valid until the arrays go; the file's space goes with them


def _train_on(data: methods.FitData, X, t, r, K, partial, t0: float) -> tuple[dict[str, B.LWL], dict]:
    if not len(X):
        name = data.manifest["name"]
        raise InputError(f"split {data.train_split}", f"of version {name!r} is empty: LWL has nothing to train on", "Evaluate a version with training scenes.")
    val = None
    if data.has_val:
        Xv, tv, rv, _ = lwl_views(data, data.val_split)
        val = (Xv, success(tv, rv, *HEADLINE_THRESHOLD)) if len(Xv) else None
    models, info = {}, {"views": len(X), "val_views": 0 if val is None else len(val[0]), "feature_seconds": round(time.perf_counter() - t0, 1)}
    info["variants"] = {}
    for name, th in LWL_LABELS.items():
        t1 = time.perf_counter()
        y = success(t, r, *th).reshape(-1)
        models[name], fit = B.train_lwl(X, y, val, K, epochs=data.lwl_epochs, seed=data.seed, resume=partial and partial(name))
        info["variants"][name] = {
            "label_threshold": threshold_key(*th),
            "positives": float(np.mean(y)),
            **fit,
            "seconds": round(time.perf_counter() - t1, 1),
        }
    return models, info | {"seconds": round(time.perf_counter() - t0, 1)}
