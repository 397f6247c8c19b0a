"""Every method that scores a LocMap, in one registry: the selection evaluation, the planning evaluation and the
benchmarks iterate it, so adding a method is one class and one ``@register`` (docs/architecture.md).

A method sees one ``MapLevel`` (a shard's map at one sparsity level, with the landmark filter every method shares)
and scores one waypoint of it: an H x W grid per row it reports (``score``). It may first ``fit`` on the version's
train and val splits (never the evaluated split) and say what it learnt (the dict goes into results.json).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np

from model.observations import MATCHABLE, OCCLUSION_TESTS
from pipeline.contract import HEADLINE, HEADLINE_THRESHOLD, MAX_REPROJ_ERROR_PX, success  # noqa: F401  (the shared landmark filter, read as M.MAX_REPROJ_ERROR_PX)

from .levels import FitData, MapLevel, map_level, shard_levels, shared_map, split_levels  # noqa: F401  (the methods' inputs, read here too)


class Method:
    """A LocMap scorer. ``score`` returns {row: grid}; most methods report one row, their own name. ``sees`` says in
    words what of the map it reads (the report's "what each method sees")."""

    name: str = ""
    sees: str = ""
    learns: bool = False  # True: ``fit`` learns from a version's data and the method cannot score without it

    def fit(self, data: FitData) -> dict:
        return {}

    def state(self) -> dict | None:
        """What ``fit`` learned, as tensors and plain values (model.methods.fitted keeps it beside a model); None: nothing
        (the method scores a map as it is)."""
        return None

    def load_state(self, state: dict) -> None:
        """Take back what ``state`` gave, in place of ``fit``."""
        raise NotImplementedError(f"{self.name} keeps no fitted state")

    def score(self, L: MapLevel, w: int) -> dict[str, np.ndarray]:
        raise NotImplementedError

    def score_cells(self, L: MapLevel, w: int, cells: np.ndarray) -> dict[str, np.ndarray]:
        """{row: (len(cells),)} the scores of some cells only (flat indices): the local planners ask for the views
        near the previous one. Methods that score views one at a time override it to score only those."""
        return {k: g.reshape(-1)[cells] for k, g in self.score(L, w).items()}

    def reported(self) -> dict[str, str]:
        """{name in the results: score row}: rows not listed stay in the per-level figures only (FIF's variants)."""
        return {self.name: self.name}

    def at_grid(self, rows: int, cols: int) -> Method:
        """The method at another grid (for the latency table); most need nothing new."""
        return self


REGISTRY: dict[str, Callable[[], Method]] = {}


def register(name: str) -> Callable:
    """Class decorator: the method under ``name`` in every evaluation."""

    def deco(cls):
        REGISTRY[name] = cls
        cls.name = name
        return cls

    return deco


def baselines(names: tuple[str, ...] | None = None) -> list[Method]:
    """Fresh instances of the registered methods (all, or ``names`` in order)."""
    unknown = [n for n in names or () if n not in REGISTRY]
    if unknown:
        from pipeline.errors import InputError

        raise InputError("--methods", f"names {unknown}", f"Use registered methods: {', '.join(REGISTRY)}.")
    return [REGISTRY[n]() for n in (names or REGISTRY)]


def model_free() -> list[str]:
    """The registered methods that score a map without training data (``actloc predict --method``)."""
    return [n for n, cls in REGISTRY.items() if not cls.learns]


# --------------------------------------------------------------------------------------------- the baselines
@register("lwl")
class LearningWhereToLook(Method):
    sees = "the visible landmarks' pixels and camera-frame points, binned 30 x 30 per view"
    learns = True

    def fit(self, data: FitData) -> dict:
        from .lwl_training import train_lwl_on

        self.models, info = train_lwl_on(data)
        return info

    def state(self) -> dict:
        """Each variant's weights in float16 (half the size; its scores move by ~1e-3), its standardisation as it is."""
        small = lambda t: t if t.numel() <= 64 else t.half()  # noqa: E731
        return {"bins": next(iter(self.models.values())).bins, "models": {k: {n: small(t) for n, t in m.state_dict().items()} for k, m in self.models.items()}}

    def load_state(self, state: dict) -> None:
        from .lwl_training import lwl_models

        self.models = lwl_models(state["bins"], state["models"])

    def score(self, L: MapLevel, w: int) -> dict[str, np.ndarray]:
        from . import baselines as B

        feats = B.view_features(L.xyz, L.waypoints[w], L.grid, L.K)
        return {name: B.lwl_apply(m, feats).reshape(L.grid.rows, L.grid.cols) for name, m in self.models.items()}

    def score_cells(self, L: MapLevel, w: int, cells: np.ndarray) -> dict[str, np.ndarray]:
        from . import baselines as B

        feats = B.view_features(L.xyz, L.waypoints[w], L.grid, L.K, cells)
        return {name: B.lwl_apply(m, feats) for name, m in self.models.items()}

    def reported(self) -> dict[str, str]:
        return {k: k for k in self.models}


@register("fif")
class FisherInformationField(Method):
    sees = "the visible landmarks' camera-frame positions (Fisher information of their observations)"

    def fit(self, data: FitData) -> dict:
        """The variant (information form and score) by selection success on val (level 0, the headline threshold)."""
        from . import baselines as B
        from .metrics import selection_success

        split = data.val_split if data.has_val else data.train_split
        scores: dict[str, list] = {}
        t, r = [], []
        for L in data.levels_of(split, (0,)):
            for w in range(len(L.waypoints)):
                for k, g in B.fif(L.xyz, L.waypoints[w], L.grid, L.K).items():
                    scores.setdefault(k, []).append(g)
                t.append(L.t_err[w])
                r.append(L.r_err[w])
        if not scores:
            self.variant = next(iter(B.FIF_SCORES))
            return {"variant": self.variant, "chosen_on": None, "success": {}}
        T, R = np.stack(t), np.stack(r)
        got = {k: selection_success(np.stack(v), T, R, (HEADLINE_THRESHOLD,))[HEADLINE] for k, v in scores.items()}
        self.variant = max(got, key=got.get)
        return {"variant": self.variant, "chosen_on": split, "success": got}

    def state(self) -> dict:
        return {"variant": self.variant}

    def load_state(self, state: dict) -> None:
        self.variant = str(state["variant"])

    def score(self, L: MapLevel, w: int) -> dict[str, np.ndarray]:
        from . import baselines as B

        return {f"fif_{k}": s for k, s in B.fif(L.xyz, L.waypoints[w], L.grid, L.K).items()}

    def score_cells(self, L: MapLevel, w: int, cells: np.ndarray) -> dict[str, np.ndarray]:
        from . import baselines as B

        return {f"fif_{k}": s for k, s in B.fif(L.xyz, L.waypoints[w], L.grid, L.K, cells).items()}

    def reported(self) -> dict[str, str]:
        return {"fif": f"fif_{getattr(self, 'variant', 'min_eig')}"}


@register("max_visibility")
class MaxVisibility(Method):
    sees = "the number of visible landmarks per cell"

    def score(self, L: MapLevel, w: int) -> dict[str, np.ndarray]:
        from . import baselines as B

        return {self.name: B.max_visibility(L.xyz, L.waypoints[w], L.grid, L.K)}


@register("matchable")
class Matchable(Method):
    """Max-visibility that counts only what SIFT could match: the in-view landmarks some map camera observed from
    within ``max_angle_deg`` of the query's ray and ``max_ratio`` of its distance, and that the ``occlusion`` tests
    leave (``zbuffer``: no nearer landmark of the map hides it; ``carve``: the query's ray to it crosses only space the
    map's rays crossed). Ties go to the plain count. Reads the map's tracks (a COLMAP model's ``points3D``), so it
    answers on users' models too."""

    sees = "the number of visible landmarks per cell that a map camera observed from a similar ray and distance (the map's tracks)"

    def __init__(self, max_angle_deg: float | None = None, max_ratio: float | None = None, occlusion: tuple[str, ...] | None = None):
        given = {"max_angle_deg": max_angle_deg, "max_ratio": max_ratio, "occlusion": None if occlusion is None else tuple(occlusion)}
        self.params = MATCHABLE | {k: v for k, v in given.items() if v is not None}
        if unknown := set(self.params["occlusion"]) - set(OCCLUSION_TESTS):
            raise ValueError(f"unknown occlusion tests {sorted(unknown)}: use {OCCLUSION_TESTS}")
        self._map: tuple[tuple, dict] | None = None  # one map's footprints / carved space at a time

    def fit(self, data: FitData) -> dict:
        return {k: list(v) if isinstance(v, tuple) else v for k, v in self.params.items()}  # chosen on val once, not per evaluation

    def _per_map(self, L: MapLevel) -> dict:
        from model import observations as O

        key = (L.scene_id, L.level, len(L.xyz), id(L))
        if self._map is None or self._map[0] != key:
            occ, got = self.params["occlusion"], {}
            if "zbuffer" in occ:
                got["foot"] = O.footprints(L.xyz)
            if "carve" in occ:
                got["carved"] = O.carve(L.xyz, L.center, L.observations(self.name))
            self._map = (key, got)
        return self._map[1]

    def keep(self, L: MapLevel, w: int) -> np.ndarray:
        """(n,) bool: the landmarks this method counts for waypoint ``w``."""
        from model import observations as O

        x = L.waypoints[w]
        keep = O.seen_like(L.xyz, L.center, L.observations(self.name), x, self.params["max_angle_deg"], self.params["max_ratio"])
        m = self._per_map(L)
        if "foot" in m:
            keep &= O.unoccluded(L.xyz, x, m["foot"])
        if "carved" in m:
            keep &= O.unblocked(L.xyz, x, m["carved"])
        return keep

    def score(self, L: MapLevel, w: int) -> dict[str, np.ndarray]:
        from pipeline.frustum import frustum_counts

        x = L.waypoints[w]
        n = frustum_counts(L.xyz, x, L.grid, L.K, keep=self.keep(L, w))
        return {self.name: count_ties_broken(n, frustum_counts(L.xyz, x, L.grid, L.K))}


def count_ties_broken(counts: np.ndarray, plain: np.ndarray) -> np.ndarray:
    """``counts`` (whole numbers per cell, last two axes a waypoint's grid) with ties broken by the ``plain`` count:
    adds less than 1/2, so no order of ``counts`` changes."""
    plain = np.asarray(plain, np.float64)
    return (np.asarray(counts, np.float64) + plain / (2.0 * (1.0 + plain.max(axis=(-2, -1), keepdims=True)))).astype(np.float32)


# LightGBM's settings (benchmarks/signal.py compared the feature groups by leave-one-home-out on train + val homes)
GBDT_PARAMS = {"groups": ("A", "B", "C"), "n_estimators": 400, "learning_rate": 0.05, "num_leaves": 31, "min_child_samples": 40, "early_stopping": 30}


def cell_table(levels, groups: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every cell of every waypoint of ``levels`` (MapLevels): features (model.methods.cell_features), success at the
    headline threshold, and the waypoint each row belongs to (a running index)."""
    from .cell_features import CellFeatures

    X, y, wp = [], [], []
    k = 0
    for L in levels:
        f = CellFeatures(L, groups)
        for w in range(len(L.waypoints)):
            X.append(f(w))
            y.append(success(L.t_err[w], L.r_err[w], *HEADLINE_THRESHOLD).reshape(-1))
            wp.append(np.full(L.grid.rows * L.grid.cols, k))
            k += 1
    if not X:
        return np.zeros((0, 0), np.float32), np.zeros(0, bool), np.zeros(0, np.int64)
    return np.concatenate(X), np.concatenate(y), np.concatenate(wp)


def train_gbdt(X: np.ndarray, y: np.ndarray, val: tuple[np.ndarray, np.ndarray] | None = None, params: dict = GBDT_PARAMS, threads: int = 2):
    """A LightGBM booster of a cell's success (binary log loss); stopped on ``val``'s when given (with both classes)."""
    import lightgbm

    p = {"objective": "binary", "learning_rate": params["learning_rate"], "num_leaves": params["num_leaves"],
         "min_child_samples": params["min_child_samples"], "seed": 0, "deterministic": True, "force_col_wise": True,
         "num_threads": threads, "verbose": -1}  # fmt: skip
    train = lightgbm.Dataset(X, y.astype(np.float64))
    if val is not None and len(val[1]) and val[1].any() and not val[1].all():
        v = lightgbm.Dataset(val[0], val[1].astype(np.float64), reference=train)
        stop = [lightgbm.early_stopping(params["early_stopping"], verbose=False)]
        return lightgbm.train(p, train, params["n_estimators"], valid_sets=[v], callbacks=stop)
    return lightgbm.train(p, train, params["n_estimators"])


@register("gbdt")
class GBDT(Method):
    """A cheap learned per-cell baseline: LightGBM on the features of model.methods.cell_features (the count, depth and image
    spread, and what the map's tracks give: matchable counts and map-only occlusion), trained on the train split,
    stopped on val. Reads a COLMAP model's tracks, like `matchable`."""

    sees = (
        "per cell: the count, depths, image spread and Fisher information of the visible landmarks, and the map's tracks (matchable "
        "counts, occlusion by the map's own landmarks); LightGBM"
    )
    learns = True

    def __init__(self, params: dict | None = None):
        self.params = GBDT_PARAMS | (params or {})
        self._features: tuple[tuple, object] | None = None

    def fit(self, data: FitData) -> dict:
        groups = tuple(self.params["groups"])
        X, y, _ = cell_table(data.levels_of(data.train_split), groups)
        if not len(y):
            from pipeline.errors import InputError

            raise InputError("gbdt", "has no train split to learn from", "Evaluate with --fit-root/--fit-version naming a version with train homes.")
        val = cell_table(data.levels_of(data.val_split), groups)[:2] if data.has_val else None
        self.model = train_gbdt(X, y, val, self.params)
        from .cell_features import names

        imp = dict(zip(names(groups), self.model.feature_importance("gain").round(1).tolist(), strict=True))
        return {"groups": list(groups), "train_cells": int(len(y)), "trees": int(self.model.num_trees()), "importance_gain": imp}

    def state(self) -> dict:
        return {"params": {k: list(v) if isinstance(v, tuple) else v for k, v in self.params.items()}, "model": self.model.model_to_string()}

    def load_state(self, state: dict) -> None:
        import lightgbm

        self.params = GBDT_PARAMS | {k: tuple(v) if isinstance(v, list) else v for k, v in state["params"].items()}
        self.model = lightgbm.Booster(model_str=state["model"])

    def score(self, L: MapLevel, w: int) -> dict[str, np.ndarray]:
        from .cell_features import CellFeatures

        key = (L.scene_id, L.level, len(L.xyz), id(L))
        if self._features is None or self._features[0] != key:
            self._features = (key, CellFeatures(L, tuple(self.params["groups"])))
        p = self.model.predict(self._features[1](w), num_threads=1)
        return {self.name: p.reshape(L.grid.rows, L.grid.cols).astype(np.float32)}


@register("prior")
class Prior(Method):
    """The floor every learned method must clear: the train split's success rate per cell (headline threshold), per
    sparsity level, the same grid for every waypoint. It knows which directions tend to work but nothing of the map;
    a model that does not beat it does not use the map."""

    sees = "no map; the train split's success rate per cell (one LocMap for every waypoint)"
    learns = True

    def fit(self, data: FitData) -> dict:
        self.grids = train_prior(data)
        return {}

    def state(self) -> dict:
        import torch

        return {"grids": {str(lvl): torch.from_numpy(np.asarray(g, np.float64)) for lvl, g in self.grids.items()}}

    def load_state(self, state: dict) -> None:
        self.grids = {int(lvl): g.numpy() for lvl, g in state["grids"].items()}

    def score(self, L: MapLevel, w: int) -> dict[str, np.ndarray]:
        g = self.grids.get(L.level, self.grids.get(0))
        ok = g is not None and g.shape == (L.grid.rows, L.grid.cols)  # the latency table's other grids: no prior there
        return {self.name: g if ok else np.zeros((L.grid.rows, L.grid.cols))}


def train_prior(data: FitData) -> dict[int, np.ndarray]:
    sums: dict[int, np.ndarray] = {}
    counts: dict[int, int] = {}
    for L in data.levels_of(data.train_split):
        ok = success(L.t_err, L.r_err, *HEADLINE_THRESHOLD).astype(np.float64)
        sums[L.level] = sums.get(L.level, 0.0) + ok.sum(axis=0)
        counts[L.level] = counts.get(L.level, 0) + len(ok)
    return {lvl: sums[lvl] / counts[lvl] for lvl in sums}


# ----------------------------------------------------------------------------------------------------- ActLoc
@contextlib.contextmanager
def _one_torch_thread(on: bool):
    """Torch on one thread inside (when ``on``), its own count restored after."""
    import torch

    threads = torch.get_num_threads()
    if on:
        torch.set_num_threads(1)
    try:
        yield
    finally:
        if on:
            torch.set_num_threads(threads)


def _pool():
    """One worker thread: a waypoint's per-cell counts run there beside its other inputs (both release the GIL)."""
    from pipeline.procs import thread_pool

    return thread_pool(1, "actloc-inputs")


class ActLocMethod(Method):
    """A trained checkpoint with the reader settings it was trained with, on a device. Not in the registry: one
    instance per checkpoint evaluated (``actloc``, ablations as ``actloc_<variant>``)."""

    def __init__(self, model, cfg, seen_scenes: frozenset[str] = frozenset(), name: str = "actloc"):
        import torch  # noqa: F401  (the model is a torch module)

        from model.inputs import view_camera
        from model.train import sample_config

        self.model, self.cfg, self.name = model.eval(), cfg, name
        self.device = next(model.parameters()).device
        self.seen_scenes = seen_scenes  # the scenes it was trained and validated on (unknown, empty, for older checkpoints)
        self.sample = sample_config(cfg)
        self.variant = model.cfg.variant
        self.view = view_camera(model.cfg)  # grid and camera of the visibility input
        self.draws, self.turns = 1, 1  # test-time averaging (``predict``): none unless asked for
        self.count_weight = 0.0  # odds times ((1 + landmarks in view) / (1 + the most)) ** weight (``count_weighted``): none unless asked for
        self._tracks: tuple = (None, None)  # one map level's MapTracks at a time (``map_tracks``)
        self.trace = True  # run the token streams as a TorchScript trace (``_token_logits``): the same kernels, without Python's per-module cost
        self._traced = None  # the trace of the model's token streams (``_token_logits``)

    @classmethod
    def load(cls, checkpoint: Path, device: str = "cpu", name: str = "actloc") -> ActLocMethod:
        from model import registry
        from model.train import resolve_device, train_config

        model, ck = registry.load(Path(checkpoint), resolve_device(device))
        meta = ck.get("meta", {})
        seen = frozenset(meta.get("train_scenes", [])) | frozenset(meta.get("val_scenes", []))
        return cls(model, train_config(**ck["train_config"]), seen, name)

    @property
    def sees(self) -> str:
        s = self.sample
        vis = ", and the number of visible landmarks per cell (log-scaled) from every landmark of the level" if s.visibility else ""
        vis += ", and per cell the `matchable` counts (seen from a similar ray by a map camera, unhidden; the map's tracks)" if s.matchable else ""
        trk = "; per landmark, what the map's tracks say of it (from where and how far it was seen, hidden or not)" if s.tracks else ""
        trk += ", the cell readout's attention biased by it" if self.model.cfg.bias_columns else ""
        box = " x ".join(f"{2 * h:g}" for h in s.crop_half_extent_m)
        tta = f"; its answer averaged over {self.draws} subsample draws x {self.turns} yaw turns of the map" if self.draws * self.turns > 1 else ""
        tta += (f"; beside it, {self.name}_counted: its odds times ((1 + landmarks in view) / (1 + the most any cell sees)) ** "
                f"{self.count_weight:g}") if self.count_weight else ""  # fmt: skip
        return (f"the landmarks in a {box} m box around the waypoint (xyz and RGB), at most {s.max_landmarks} of them ({s.subsample} "
                f"subsample), the {s.max_cameras or 'all'} map cameras nearest the waypoint (centre and orientation){vis}{trk}{tta}")  # fmt: skip

    def inputs(self) -> dict:
        s = self.sample
        return {"crop_m": [2 * h for h in s.crop_half_extent_m], "max_landmarks": s.max_landmarks, "subsample": s.subsample,
                "max_cameras": s.max_cameras, "visibility": s.visibility, "tracks": s.tracks, "matchable": s.matchable,
                "observation_bias": bool(self.model.cfg.bias_columns), "test_draws": self.draws, "test_turns": self.turns,
                "test_count_weight": self.count_weight}  # fmt: skip

    def at_grid(self, rows: int, cols: int) -> ActLocMethod:
        """The same architecture and test-time settings at another grid, its readout's queries as a model made for
        that grid has them (``ActLocConfig.query_cells``; fresh weights: for timing, which weights do not change)."""
        from model.actloc import QUERY_CELLS, ActLoc

        cfg = replace(self.model.cfg, rows=rows, cols=cols, query_cells=QUERY_CELLS)
        m = ActLocMethod(ActLoc(cfg).to(self.device), self.cfg, self.seen_scenes, self.name)
        m.draws, m.turns, m.count_weight = self.draws, self.turns, self.count_weight
        return m

    def reaches(self, xyz, waypoints: np.ndarray) -> list[np.ndarray]:
        """Per waypoint the landmarks its inputs can read (``model.inputs.reach``): found once, then every input is
        made from those alone (the same answer as from the whole map, at a fraction of the cost on a large one)."""
        from model.inputs import reach

        return [reach(xyz, x, self.sample) for x in waypoints]

    def waypoint_tracks(self, xyz, err, center, waypoints: np.ndarray, tracks, reaches=None, later: bool = False) -> list[tuple]:
        """Per waypoint its WaypointTracks and matchable grids (None without that input), in the unturned world: made
        once per waypoint, whatever the number of test-time turns and draws; ``later``: each grid a Future, counted
        on the second core after what it was given before."""
        from model.inputs import WaypointTracks

        s = self.sample
        if not (s.tracks or s.matchable):
            return [(None, None)] * len(waypoints)
        if tracks is None:
            raise ValueError("this model reads the map's tracks: pass tracks=MapTracks (ActLocMethod.map_tracks)")
        reaches = reaches if reaches is not None else self.reaches(xyz, waypoints)
        wts = [WaypointTracks.at(xyz, center, tracks, x, r) for x, r in zip(waypoints, reaches, strict=True)]
        if not s.matchable:
            return [(wt, None) for wt in wts]
        return [(wt, _pool().submit(wt.grids, err, *self.view, s) if later else wt.grids(err, *self.view, s)) for wt in wts]

    def batch(
        self,
        xyz,
        rgb,
        err,
        center,
        q,
        waypoints: np.ndarray,
        keys,
        track=None,
        shift: int = 0,
        visibility=None,
        tracks=None,
        per=None,
        reaches=None,
        grids: bool = True,
    ) -> dict:
        """Model inputs of ``waypoints`` on one map, on the model's device; ``keys[i]`` (an int or a tuple of ints) seeds
        waypoint i's subsample; ``track``: the landmarks' track lengths (with the reliability input); ``shift``: each
        waypoint's world turned about its vertical by that many yaw columns (``rotate_map``); ``visibility``: each
        waypoint's visibility input in the unturned world, when known (a turn rolls it by ``shift`` columns instead of
        counting every landmark again: the count turns with the world, up to landmarks on a frustum's edge);
        ``tracks``: the map's ``MapTracks`` (with the track inputs; read from the unturned world, which they do not
        depend on, and rolled like the visibility input), or ``per``: ``waypoint_tracks`` of these waypoints;
        ``reaches``: ``reaches`` of these waypoints, when known. ``grids=False``: the tokens only, without the per-cell
        grids that are known (``grid_inputs`` makes them)."""
        import torch

        from model.inputs import collate, inference_item, rotate_map, turned_crop_candidates, visibility_input

        s = self.sample
        reaches = reaches if reaches is not None else self.reaches(xyz, waypoints)
        per = per if per is not None else self.waypoint_tracks(xyz, err, center, waypoints, tracks, reaches)
        items, plain = [], replace(s, visibility=False, matchable=False)
        for i, (x, k) in enumerate(zip(waypoints, keys, strict=True)):
            near = reaches[i]  # every input below reads only these landmarks
            if visibility is not None or not s.visibility:  # the tokens read only the crop (or what turns into it)
                near = turned_crop_candidates(xyz, x, s.crop_half_extent_m, among=near)
            pts, col, e, tr = xyz[near], rgb[near], err[near], None if track is None else track[near]
            pts, cen, quat = rotate_map(pts, center, q, x, shift * 360.0 / self.model.cfg.cols) if shift else (pts, center, q)
            rng = np.random.default_rng([s.seed, *np.atleast_1d(k).tolist()])
            wt = per[i][0]
            feats = None if wt is None else (lambda j, near=near, wt=wt: wt.features(near[j]))
            item = inference_item(pts, col, e, cen, quat, x, plain, rng, track=tr, tracks_of=feats)
            if s.visibility and visibility is None:  # counted in the turned world
                item["visibility"] = torch.from_numpy(visibility_input(pts, e, x, *self.view, s))
            items.append(item)
        out = collate(items)
        if grids:
            out |= self.grid_inputs(shift, visibility, per)
        return {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in out.items()}

    def grid_inputs(self, shift: int, visibility, per) -> dict:
        """The per-cell grids the model reads, rolled by ``shift``: the visibility input when given (``visibility``, or a
        Future of it) and the `matchable` counts of ``per`` (each a grid or a Future of one), on the model's device."""
        from concurrent.futures import Future

        import torch

        def done(x):
            return x.result() if isinstance(x, Future) else x

        out = {}
        if self.sample.visibility and visibility is not None:
            out["visibility"] = torch.from_numpy(np.stack([np.roll(v, shift, axis=1) for v in done(visibility)]))
        if self.sample.matchable:
            out["matchable"] = torch.from_numpy(np.stack([np.roll(done(g), shift, axis=2) for _, g in per]))
        return {k: v.to(self.device) for k, v in out.items()}

    def run(self, batch: dict) -> np.ndarray:
        """(B, H, W) P(success) of a ``batch``: the one place a checkpoint is run."""
        return self._answer(batch)

    def _answer(self, tokens: dict, grids=None) -> np.ndarray:
        """P(success) from a batch's tokens and, when the model reads them, its per-cell grids (in ``tokens``, or a
        function that makes them, called after the token streams ran: inference counts them meanwhile on another
        core); the logits are ``model(batch)``'s."""
        import torch

        from model.train import p_good

        with torch.inference_mode():
            if not hasattr(self.model, "token_logits"):  # a plain module (a test's stand-in)
                return p_good(self.model(tokens if grids is None else {**tokens, **grids()}), self.cfg).float().cpu().numpy()
            logits = self._token_logits(tokens)
            if self.model.visibility is not None:
                logits = logits + self.model.grid_logits(tokens if grids is None else {**tokens, **grids()})
            return p_good(logits, self.cfg).float().cpu().numpy()

    def _token_logits(self, batch: dict):
        """The token streams' logits (``ActLoc.token_logits``); traced once (the trace takes any batch size and token
        count and gives the eager model's logits bit for bit, tests/test_inference_exact.py). A sample with no landmark
        or no camera takes the eager model: the trace keeps only the branch it saw, where every sample has both."""
        import torch

        from model.actloc import TokenLogits

        tensors = {k: batch[k] for k in ("landmarks", "landmark_mask", "cameras", "camera_mask")}
        empty = not bool(tensors["landmark_mask"].any(dim=1).all()) or not bool(tensors["camera_mask"].any(dim=1).all())
        if not self.trace or empty or self.model.training:
            return self.model.token_logits(tensors)
        if self._traced is None:
            import warnings

            with torch.no_grad(), warnings.catch_warnings():
                warnings.simplefilter("ignore", torch.jit.TracerWarning)  # the branches above, which the guard covers
                warnings.simplefilter("ignore", DeprecationWarning)  # TorchScript's; torch is pinned (docs/known-issues.md)
                self._traced = torch.jit.trace(TokenLogits(self.model), (tensors,), strict=False, check_trace=False)
        return self._traced(tensors)

    def predict(self, xyz, rgb, err, center, q, waypoints: np.ndarray, keys, track=None, weigh: bool = True, tracks=None) -> np.ndarray:
        """(B, H, W) P(success) of ``waypoints`` (evaluation, planning and predict all come here). With test-time
        averaging, the mean over ``draws`` landmark subsamples (draw j > 0 seeded by (key, j)) times ``turns`` turns of
        the world by ``cols / turns`` yaw columns, each turned answer rolled back to the world's own yaw. The visibility
        input is counted once per waypoint and rolled with each turn. With ``count_weight``, the answer's odds are then
        weighed by the landmarks in each cell's view (``count_weighted``), unless ``weigh`` is False."""
        import torch

        W = self.count_weight if weigh else 0.0
        reaches = self.reaches(xyz, waypoints)
        counts = self.sample.visibility or W  # counted once per waypoint, whatever the turns and draws
        # with a second core the visibility count and then the `matchable` counts run there, while this one makes the
        # occlusion test, the tokens and the token streams' logits (torch on this core alone: its second thread would
        # slow the counts by half); only the per-cell head waits for them
        beside = counts and torch.get_num_threads() > 1
        total = None
        with _one_torch_thread(beside):
            vis = _pool().submit(self.visibility, xyz, err, waypoints, reaches, 1) if beside else None
            vis = self.visibility(xyz, err, waypoints, reaches) if counts and not beside else vis
            per = self.waypoint_tracks(xyz, err, center, waypoints, tracks, reaches, later=beside)  # the matchable counts after it
            for j in range(self.draws):
                ks = list(keys) if j == 0 else [(*np.atleast_1d(k).tolist(), j) for k in keys]
                for s in range(self.turns):
                    shift = s * self.model.cfg.cols // self.turns
                    b = self.batch(xyz, rgb, err, center, q, waypoints, ks, track, shift, vis, per=per, reaches=reaches, grids=False)
                    p = np.roll(self._answer(b, lambda shift=shift: self.grid_inputs(shift, vis, per)), -shift, axis=2)
                    total = p if total is None else total + p
            p = total / (self.draws * self.turns)
            return count_weighted(p, vis.result() if beside else vis, W) if W else p

    def visibility(self, xyz, err, waypoints: np.ndarray, reaches=None, threads: int | None = None) -> np.ndarray:
        """(B, H, W) the visibility input of each waypoint (``model.inputs.visibility_input``) on this model's grid."""
        from model.inputs import visibility_input

        reaches = reaches if reaches is not None else self.reaches(xyz, waypoints)
        return np.stack([visibility_input(xyz[r], err[r], x, *self.view, self.sample, threads) for x, r in zip(waypoints, reaches, strict=True)])

    @property
    def paper_inputs(self) -> bool:
        """Only what the released model reads: landmarks (xyz, RGB) and cameras, pooled by the released head."""
        s = self.sample
        return not (s.visibility or s.tracks or s.matchable or s.density or s.reliability) and self.model.cfg.readout == "mean"

    @property
    def reads_tracks(self) -> bool:
        return self.sample.tracks or self.sample.matchable

    def map_tracks(self, L: MapLevel):
        """``L``'s MapTracks when the model reads them (None otherwise), made once per map level; InputError naming
        the map when it carries no tracks."""
        from model.inputs import MapTracks

        if not self.reads_tracks:
            return None
        key = (L.scene_id, L.level, len(L.xyz), id(L.xyz))
        if self._tracks[0] != key:
            self._tracks = (key, MapTracks.of(L.xyz, L.observations(self.name)))
        return self._tracks[1]

    def on(self, L: MapLevel, ws, weigh: bool = True) -> np.ndarray:
        """(len(ws), H, W) P(success) at waypoints ``ws`` of a map level, each seeded by its index."""
        ws = list(ws)
        return self.predict(L.xyz, L.rgb, L.err, L.center, L.q, L.waypoints[ws], ws, L.track, weigh, self.map_tracks(L))

    def probabilities(self, L: MapLevel, w: int) -> np.ndarray:
        return self.on(L, [w])[0]

    __call__ = probabilities

    def score(self, L: MapLevel, w: int) -> dict[str, np.ndarray]:
        """The network's own answer under its name; with a count weight, the weighted odds beside it as
        ``<name>_counted`` (a method of its own: never the `actloc` row)."""
        p = self.on(L, [w], weigh=False)[0]
        if not self.count_weight:
            return {self.name: p}
        vis = self.visibility(L.xyz, L.err, L.waypoints[w : w + 1])[0]
        return {self.name: p, f"{self.name}_counted": count_weighted(p, vis, self.count_weight)}

    def reported(self) -> dict[str, str]:
        return {self.name: self.name} | ({f"{self.name}_counted": f"{self.name}_counted"} if self.count_weight else {})


def count_weighted(p: np.ndarray, visibility: np.ndarray, weight: float) -> np.ndarray:
    """(..., H, W) P(success) whose odds are multiplied by ((1 + n) / (1 + n_max)) ** ``weight``, n the landmarks in
    the cell's view and n_max the most any cell of that waypoint sees (``visibility``: ``model.inputs.
    visibility_input``, log1p(n) scaled). A test-time setting chosen on val (benchmarks.tta): 0 is the model's own
    answer; as it grows, the argmax tends to max-visibility's, the model's answer breaking its ties. Relative to the best
    cell, so no answer rises and none saturates at 1 (which would tie the argmax). It trusts the count as much as the
    val homes say it should, where a handful of training homes taught the network less about it than counting knows."""
    from model.inputs import VISIBILITY_SCALE

    v = visibility.astype(np.float64)
    q = np.clip(p.astype(np.float64), 1e-12, 1 - 1e-12)
    logit = np.log(q) - np.log1p(-q) + weight * VISIBILITY_SCALE * (v - v.max(axis=(-2, -1), keepdims=True))
    return (1.0 / (1.0 + np.exp(-np.clip(logit, -700, 700)))).astype(np.float32)


def test_time_label(tta: tuple[int, int] = (1, 1), count_weight: float = 0.0) -> str:
    """How a scoring log names ActLoc's test-time settings ("" for none): each setting is a scoring of its own."""
    out = "" if tuple(tta) == (1, 1) else f", tta {tta[0]}x{tta[1]}"
    return out + (f", count weight {count_weight:g}" if count_weight else "")


def check_unseen(method: ActLocMethod, checkpoint: Path, manifest: dict, split: str) -> None:
    """The leak check: a checkpoint is never scored on scenes it was trained or validated on."""
    from pipeline.errors import InputError

    ids = set(manifest["splits"].get(split, []))
    leaked = sorted(ids & method.seen_scenes)
    if leaked:
        raise InputError(
            checkpoint,
            f"was trained or validated on {len(leaked)} of the {len(ids)} {split} scenes of version {manifest['name']!r} ({', '.join(leaked[:3])})",
            "Evaluate it on the version it was trained on, or train on this version.",
        )


def actloc_methods(checkpoints: list[Path], manifest: dict, split: str, device: str = "cpu", tta: tuple[int, int] = (1, 1),
                   count_weight: float = 0.0) -> list[ActLocMethod]:  # fmt: skip
    """One method per checkpoint, leak-checked, named actloc, actloc_<variant> (ablations; actloc_paper for one with only the
    released model's inputs), actloc_<k>; ``tta``: its
    test-time averaging, (draws, turns); ``count_weight``: see ``count_weighted``."""
    from model import registry

    out: list[ActLocMethod] = []
    for ck in checkpoints:
        m = ActLocMethod.load(ck, device)
        m.draws, m.turns = tta
        m.count_weight = float(count_weight)
        check_unseen(m, ck, manifest, split)
        names = [o.name for o in out]
        m.name = "actloc" if not names else f"actloc_{m.variant}" if f"actloc_{m.variant}" not in names else f"actloc_{len(names)}"
        if names and m.paper_inputs and m.variant == "full" and "actloc_paper" not in names:
            m.name = "actloc_paper"  # the paper-faithful ablation beside a model that reads more
        if names and Path(ck).resolve() == registry.PRETRAINED.resolve():
            m.name = "pretrained"  # the committed model beside the one just trained
        out.append(m)
    return out


def timed_scores(methods: list[Method], L: MapLevel, w: int) -> tuple[dict[str, np.ndarray], dict[str, float]]:
    """Every method's rows for one waypoint, and the seconds each method took."""
    scores, secs = {}, {}
    for m in methods:
        t0 = time.perf_counter()
        scores |= m.score(L, w)
        secs[m.name] = time.perf_counter() - t0
    return scores, secs
