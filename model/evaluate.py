"""Stage: evaluate ActLoc and the paper's baselines on a version's test split (paper Table 1 protocol),
selection success against sparsity, ms per waypoint and against grid size; writes a report folder.

Every method scores the same H x W grid from the same map (the landmarks and cameras of that sparsity
level); the argmax cell's stored error decides success at every threshold.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from pipeline.contract import HEADLINE, HEADLINE_THRESHOLD, THRESHOLDS, success, threshold_key
from pipeline.errors import InputError
from pipeline.geometry import Grid, Intrinsics
from storage.dataset import collate, inference_item
from storage.reader import ShardArrays
from storage.versions import load_version, shard_dirs

from . import baselines as B
from . import provenance
from .metrics import interval, oracle_hits, paired_difference, random_expectation, random_hits, scene_bootstrap, selection_hits, selection_success, upper_bound

METHODS = ("actloc", "lwl", "fif", "max_visibility", "prior", "random")


@dataclass(frozen=True)
class EvalConfig:
    split: str = "test"
    train_split: str = "train"  # LWL is trained here
    val_split: str = "val"  # FIF's score function is chosen here, never on the test split
    max_reproj_error_px: float = 0.5  # every method sees only these landmarks, as ActLoc's reader does (the paper filters "following LWL")
    levels: tuple[int, ...] = (0, 50)  # selection success against sparsity
    lwl_epochs: int = 300  # at most: early stopping on the val split's views decides
    latency_grids: tuple[tuple[int, int], ...] = ((6, 18), (12, 36), (24, 72))
    heatmaps: int = 2  # sample waypoints with prediction vs ground truth
    regression_tolerance: float = 0.02  # absolute drop in success that is flagged
    bootstrap_reps: int = 2000  # draws of the scene-then-waypoint bootstrap behind every interval
    seed: int = 0
    device: str = "cpu"  # where ActLoc runs (the baselines are numpy, or LWL's small MLP one view at a time: CPU)
    thresholds: tuple[tuple[float, float], ...] = field(default_factory=lambda: tuple(THRESHOLDS))


@dataclass
class _Level:
    """One shard at one sparsity level: what every method needs."""

    scene_id: str
    level: int
    xyz: np.ndarray
    rgb: np.ndarray
    err: np.ndarray
    center: np.ndarray
    q: np.ndarray
    waypoints: np.ndarray
    t_err: np.ndarray  # (n, H, W), roll 0
    r_err: np.ndarray
    grid: Grid
    K: Intrinsics
    name: str = ""  # the scene as a person knows it (source file stem), for titles


def shared_map(a: ShardArrays, level: int, max_reproj_error_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Indices of the landmarks (below the reprojection-error filter) and cameras of a level: what every method sees."""
    li, ci = a.subsets(level)
    return li[a.err[li] < max_reproj_error_px], ci


def _levels(shard: Path, levels: tuple[int, ...], max_reproj_error_px: float = EvalConfig.max_reproj_error_px):
    """The shard at each of ``levels`` it was labelled at (others are skipped), with only the landmarks whose
    reprojection error is below ``max_reproj_error_px``: the same inputs for every method."""
    a = ShardArrays(shard)
    for lvl in levels:
        if lvl in a.levels:
            li, ci = shared_map(a, lvl, max_reproj_error_px)
            t, r = a.locmap_errors(lvl)
            yield _Level(a.scene_id, lvl, a.xyz[li], a.rgb[li], a.err[li], a.center[ci], a.q[ci], a.waypoints, t, r, a.grid, a.intrinsics, a.name)


def _split_levels(root: Path, manifest: dict, split: str, levels: tuple[int, ...], cfg: EvalConfig):
    """Every shard of a split at each of ``levels``, with the landmark filter every method shares."""
    for shard in shard_dirs(root, manifest, split):
        yield from _levels(shard, tuple(levels), cfg.max_reproj_error_px)


class ActLocScorer:
    """A model with the reader settings it was trained with; scores one waypoint of a level."""

    def __init__(self, model, cfg, seen_scenes: frozenset[str] = frozenset()):
        from .train import sample_config, view_camera

        self.model, self.cfg = model.eval(), cfg
        self.device = next(model.parameters()).device
        self.seen_scenes = seen_scenes  # the scenes it was trained and validated on (unknown, empty, for older checkpoints)
        self.sample = sample_config(cfg)
        self.variant = model.cfg.variant
        self.view = view_camera(model.cfg)  # grid and camera of the visibility input

    @classmethod
    def load(cls, checkpoint: Path, device: str = "cpu") -> ActLocScorer:
        from . import registry
        from .train import resolve_device, train_config

        model, ck = registry.load(Path(checkpoint), resolve_device(device))
        meta = ck.get("meta", {})
        return cls(model, train_config(**ck["train_config"]), frozenset(meta.get("train_scenes", [])) | frozenset(meta.get("val_scenes", [])))

    def inputs(self) -> dict:
        """What this model sees of a map (the report's "what each method sees")."""
        s = self.sample
        return {"crop_m": [2 * h for h in s.crop_half_extent_m], "max_landmarks": s.max_landmarks, "subsample": s.subsample,
                "max_cameras": s.max_cameras, "visibility": s.visibility}  # fmt: skip

    def with_grid(self, rows: int, cols: int) -> ActLocScorer:
        """The same architecture at another grid (fresh weights: for timing, which weights do not change)."""
        from dataclasses import replace

        from .actloc import ActLoc

        return ActLocScorer(ActLoc(replace(self.model.cfg, rows=rows, cols=cols)), self.cfg, self.seen_scenes)

    def __call__(self, L: _Level, w: int) -> np.ndarray:
        from .train import p_good

        rng = np.random.default_rng([self.sample.seed, w])
        b = collate([inference_item(L.xyz, L.rgb, L.err, L.center, L.q, L.waypoints[w], self.sample, rng, *self.view)])
        b = {k: v.to(self.device) if torch.is_tensor(v) else v for k, v in b.items()}
        with torch.inference_mode():
            return p_good(self.model(b), self.cfg)[0].float().cpu().numpy()


LWL_LABELS = {"lwl": B.LWL_THRESHOLD, "lwl_0.25m2deg": HEADLINE_THRESHOLD}  # LWL at its reference's threshold, and at ours


def _lwl_views(root: Path, manifest: dict, split: str, cfg: EvalConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, Intrinsics | None]:
    """LWL's inputs for every view of a split at every evaluated level, cell-major per waypoint, and each view's
    errors (t, r): one feature pass serves both LWL variants and the val selection that picks their epochs."""
    feats, t, r, K = [], [], [], None
    for L in _split_levels(root, manifest, split, cfg.levels, cfg):
        K = L.K
        for w in range(len(L.waypoints)):
            feats += [B.lwl_features(v, L.K) for _, _, v in B.views(L.xyz, L.waypoints[w], L.grid, L.K)]
            t.append(L.t_err[w].reshape(-1))
            r.append(L.r_err[w].reshape(-1))
    if not feats:
        return np.zeros((0, 5 * B.LWL_BINS**2), np.float32), np.zeros((0, 0)), np.zeros((0, 0)), K
    return np.stack(feats), np.stack(t), np.stack(r), K


def lwl_cache_key(manifest: dict, cfg: EvalConfig) -> str:
    """What LWL's weights depend on: its code, its settings and the content of the shards it trains and stops on
    (their ids and _SUCCESS.json hashes), so a rebuilt map under the same version name, or changed code, trains it
    again."""
    import hashlib
    import json

    from . import provenance

    used = set(manifest["splits"].get(cfg.train_split, [])) | set(manifest["splits"].get(cfg.val_split, []))
    shards = sorted((e["scene_id"], e["shard_id"], e["success_sha256"]) for e in manifest["shards"] if e["scene_id"] in used)
    splits = {k: sorted(manifest["splits"].get(k, [])) for k in (cfg.train_split, cfg.val_split)}
    code = provenance.code_sha256(B, _lwl_views, _train_lwl, shared_map)
    key = [code, shards, splits, list(cfg.levels), cfg.lwl_epochs, cfg.max_reproj_error_px, cfg.seed, LWL_LABELS]
    return hashlib.sha256(json.dumps(key, default=list).encode()).hexdigest()[:16]


def train_lwl_on(root: Path, manifest: dict, cfg: EvalConfig) -> tuple[dict[str, B.LWL], dict]:
    """LWL at each threshold of LWL_LABELS, trained on the train split's views of every level, its epoch chosen by
    val selection success; kept under <root>/cache/lwl/ by ``lwl_cache_key``, so the selection and planning
    evaluations (and the next night's) train it once."""
    from pipeline.atomic import replacing

    cache = Path(root) / "cache" / "lwl" / f"{lwl_cache_key(manifest, cfg)}.pt"
    if cache.exists():
        saved = torch.load(cache, weights_only=False)
        models = {}
        for name, state in saved["models"].items():
            models[name] = B.LWL(saved["bins"])
            models[name].load_state_dict(state)
            models[name].eval()
        return models, saved["info"] | {"cached": True}
    models, info = _train_lwl(root, manifest, cfg)
    info["cache_key"] = cache.stem
    cache.parent.mkdir(parents=True, exist_ok=True)
    with replacing(cache) as tmp:
        torch.save({"models": {k: m.state_dict() for k, m in models.items()}, "bins": B.LWL_BINS, "info": info}, tmp)
    return models, info


def _train_lwl(root: Path, manifest: dict, cfg: EvalConfig) -> tuple[dict[str, B.LWL], dict]:
    t0 = time.perf_counter()
    X, t, r, K = _lwl_views(root, manifest, cfg.train_split, cfg)
    if not len(X):
        raise InputError(
            f"split {cfg.train_split}", f"of version {manifest['name']!r} is empty: LWL has nothing to train on", "Evaluate a version with training scenes."
        )
    val = None
    if manifest["splits"].get(cfg.val_split):
        Xv, tv, rv, _ = _lwl_views(root, manifest, cfg.val_split, cfg)
        val = (Xv, success(tv, rv, *HEADLINE_THRESHOLD)) if len(Xv) else None
    features = time.perf_counter() - t0
    models, info = {}, {"views": len(X), "val_views": 0 if val is None else len(val[0]), "feature_seconds": round(features, 1), "variants": {}}
    for name, th in LWL_LABELS.items():
        t1 = time.perf_counter()
        y = success(t, r, *th).reshape(-1)
        models[name], fit = B.train_lwl(X, y, val, K, epochs=cfg.lwl_epochs, seed=cfg.seed)
        info["variants"][name] = {"label_threshold": threshold_key(*th), "positives": float(np.mean(y)), **fit, "seconds": round(time.perf_counter() - t1, 1)}
    return models, info | {"seconds": round(time.perf_counter() - t0, 1)}


def train_prior(root: Path, manifest: dict, cfg: EvalConfig) -> dict[int, np.ndarray]:
    """The floor every learned method must clear: the training split's success rate per LocMap cell (headline
    threshold), per sparsity level, the same grid for every waypoint. It knows which directions tend to work
    (not the floor, not the ceiling) but nothing of the map; a model that does not beat it does not use the map."""
    sums: dict[int, np.ndarray] = {}
    counts: dict[int, int] = {}
    for L in _split_levels(root, manifest, cfg.train_split, cfg.levels, cfg):
        ok = success(L.t_err, L.r_err, *HEADLINE_THRESHOLD).astype(np.float64)
        sums[L.level] = sums.get(L.level, 0.0) + ok.sum(axis=0)
        counts[L.level] = counts.get(L.level, 0) + len(ok)
    return {lvl: sums[lvl] / counts[lvl] for lvl in sums}


def choose_fif(root: Path, manifest: dict, cfg: EvalConfig) -> dict:
    """FIF's score function (min eigenvalue, determinant or trace of the Fisher information), chosen by selection
    success on the validation split (level 0, the headline threshold), so the test split never tunes a method."""
    split = cfg.val_split if manifest["splits"].get(cfg.val_split) else cfg.train_split
    scores: dict[str, list] = {}
    t, r = [], []
    for L in _split_levels(root, manifest, split, (0,), cfg):
        for w in range(len(L.waypoints)):
            for k, grid in B.fif(L.xyz, L.waypoints[w], L.grid, L.K).items():
                scores.setdefault(k, []).append(grid)
            t.append(L.t_err[w])
            r.append(L.r_err[w])
    if not scores:
        return {"variant": next(iter(B.FIF_SCORES)), "chosen_on": None, "success": {}}
    T, R = np.stack(t), np.stack(r)
    success_of = {k: selection_success(np.stack(v), T, R, (HEADLINE_THRESHOLD,))[HEADLINE] for k, v in scores.items()}
    return {"variant": max(success_of, key=success_of.get), "chosen_on": split, "success": success_of}


def _score_all(L: _Level, w: int, scorers: dict) -> tuple[dict, dict]:
    """Scores per method for one waypoint, and the seconds each took."""
    scores, secs = {}, {}
    x = L.waypoints[w]
    for name, fn in scorers.items():
        t0 = time.perf_counter()
        if name == "fif":
            for k, s in B.fif(L.xyz, x, L.grid, L.K).items():
                scores[f"fif_{k}"] = s
        elif name == "max_visibility":
            scores[name] = B.max_visibility(L.xyz, x, L.grid, L.K)
        elif isinstance(fn, B.LWL):
            scores[name] = B.lwl_scores(fn, L.xyz, x, L.grid, L.K)
        elif name == "prior":
            g = fn.get(L.level, fn.get(0))
            scores[name] = g if g is not None and g.shape == (L.grid.rows, L.grid.cols) else np.zeros((L.grid.rows, L.grid.cols))  # latency grids
        else:
            scores[name] = fn(L, w)
        secs[name] = time.perf_counter() - t0
    return scores, secs


def latency_vs_grid(L: _Level, scorers: dict, grids) -> dict[str, dict[str, float]]:
    """ms per waypoint of each method at each grid size, on one real scene (ActLoc: same architecture, that grid)."""
    out: dict[str, dict[str, float]] = {}
    for rows, cols in grids:
        LG = _Level(**{**L.__dict__, "grid": Grid(rows, cols)})
        local = {name: fn.with_grid(rows, cols) if isinstance(fn, ActLocScorer) else fn for name, fn in scorers.items()}
        _score_all(LG, 0, local)  # warm
        _, secs = _score_all(LG, 0, local)
        out[f"{rows}x{cols}"] = {k: round(1000 * v, 2) for k, v in secs.items()}
    return out


def _uncertainty(acc: dict, t: np.ndarray, r: np.ndarray, fif_key: str, ths, cfg: EvalConfig) -> tuple[dict, dict]:
    """95 % intervals of every method's success (and the upper bound's) and ActLoc's paired advantage over each method
    (ActLoc minus the method on the same waypoints: > 0 where ActLoc is better), per threshold, from one two-level
    bootstrap over the test scenes and their waypoints."""
    draws = scene_bootstrap(np.asarray(acc["scene"]), cfg.bootstrap_reps, cfg.seed)
    names = {("fif" if k == fif_key else k): k for k in acc["scores"] if not k.startswith("fif_") or k == fif_key}
    ci: dict = {}
    paired: dict = {}
    for th in ths:
        key = threshold_key(*th)
        hits = {m: selection_hits(np.stack(acc["scores"][k]), t, r, th) for m, k in names.items()}
        hits["random"], hits["upper_bound"] = random_hits(t, r, th), oracle_hits(t, r, th)
        for m, h in hits.items():
            ci.setdefault(m, {})[key] = list(interval(h, draws))
            if "actloc" in hits and m not in ("actloc", "upper_bound"):
                paired.setdefault(m, {})[key] = paired_difference(hits["actloc"], h, draws)  # ActLoc minus the method
    return ci, paired


def evaluate(root: Path, version: str, checkpoints: list[Path], cfg: EvalConfig = EvalConfig(), progress=None) -> dict:
    root = Path(root)
    manifest = load_version(root, version)
    test = shard_dirs(root, manifest, cfg.split)
    if not test:
        raise InputError(f"--split {cfg.split}", f"of version {version!r} holds no scenes", "Pick a split that holds scenes (`actloc dataset show`).")
    scorers: dict = {}
    names = []
    test_ids = set(manifest["splits"][cfg.split])
    for ck in checkpoints:
        s = ActLocScorer.load(ck, cfg.device)
        leaked = sorted(test_ids & s.seen_scenes)
        if leaked:
            raise InputError(
                ck,
                f"was trained or validated on {len(leaked)} of the {len(test_ids)} {cfg.split} scenes of version {version!r} ({', '.join(leaked[:3])})",
                "Evaluate it on the version it was trained on, or train on this version.",
            )
        name = "actloc" if not names else f"actloc_{s.variant}" if f"actloc_{s.variant}" not in names else f"actloc_{len(names)}"
        names.append(name)
        scorers[name] = s
    lwl, lwl_info = train_lwl_on(root, manifest, cfg)
    fif_choice = choose_fif(root, manifest, cfg)
    scorers |= lwl | {"fif": None, "max_visibility": None, "prior": train_prior(root, manifest, cfg)}
    ths = cfg.thresholds
    per: dict[int, dict] = {}  # level -> {"scores": {method: [grids]}, "t": [...], "r": [...], "scene": [...]}
    secs: dict[str, list[float]] = {}
    sample_maps = []
    levels = [lvl for lvl in cfg.levels]
    todo = list(_split_levels(root, manifest, cfg.split, levels, cfg))
    if todo:
        _score_all(todo[0], 0, scorers)  # warm-up (lazy inits, caches) so ms per waypoint measures steady state
    it = progress(todo) if progress else todo
    first_level = None
    for L in it:
        first_level = first_level or L
        acc = per.setdefault(L.level, {"scores": {}, "t": [], "r": [], "scene": []})
        for w in range(len(L.waypoints)):
            scores, s = _score_all(L, w, scorers)
            if L.level == levels[0]:
                for k, v in s.items():
                    secs.setdefault(k, []).append(v)
            for k, v in scores.items():
                acc["scores"].setdefault(k, []).append(v)
            acc["t"].append(L.t_err[w])
            acc["r"].append(L.r_err[w])
            acc["scene"].append(L.scene_id)
            if L.level == levels[0] and "actloc" in scores and len(sample_maps) < cfg.heatmaps:
                sample_maps.append({"scene": L.scene_id, "name": L.name, "waypoint": w, "pred": scores["actloc"].tolist(),
                                    "truth": success(L.t_err[w], L.r_err[w], *HEADLINE_THRESHOLD).tolist(), "threshold": HEADLINE})  # fmt: skip
    results: dict = {
        "version": version,
        "split": cfg.split,
        "checkpoints": [str(c) for c in checkpoints],
        "levels": {},
        "lwl": lwl_info,
        "fif": fif_choice,
        "max_reproj_error_px": cfg.max_reproj_error_px,
        "inputs": {name: s.inputs() for name, s in scorers.items() if isinstance(s, ActLocScorer)},
        "provenance": provenance.record(root, version, checkpoints),
    }
    for lvl, acc in per.items():
        t, r = np.stack(acc["t"]), np.stack(acc["r"])
        methods = {k: selection_success(np.stack(v), t, r, ths) for k, v in acc["scores"].items()}
        best = f"fif_{fif_choice['variant']}"
        if best in methods:  # the paper reports FIF's best score function: chosen on the validation split
            methods["fif"] = dict(methods[best]) | {"_variant": fif_choice["variant"]}
        methods["random"] = random_expectation(t, r, ths)
        scenes = sorted(set(acc["scene"]))
        per_scene = {}
        for sc in scenes:
            m = np.array([s == sc for s in acc["scene"]])
            per_scene[sc] = {
                ("fif" if k == best else k): selection_success(np.stack(v)[m], t[m], r[m], ths)
                for k, v in acc["scores"].items()
                if not k.startswith("fif_") or k == best
            }
            per_scene[sc]["upper_bound"] = upper_bound(t[m], r[m], ths)
        ci, paired = _uncertainty(acc, t, r, best, ths, cfg)
        results["levels"][str(lvl)] = {
            "waypoints": len(t), "scenes": len(scenes), "methods": methods, "upper_bound": upper_bound(t, r, ths), "per_scene": per_scene,
            "ci": ci, "paired": paired,
        }  # fmt: skip
    base = results["levels"][str(levels[0])] if str(levels[0]) in results["levels"] else next(iter(results["levels"].values()))
    results["methods"] = {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in base["methods"].items() if not k.startswith("fif_")}
    results["upper_bound"] = base["upper_bound"]
    results["ci"], results["paired"] = base["ci"], base["paired"]
    results["ms_per_waypoint"] = {k: round(1000 * float(np.mean(v)), 2) for k, v in secs.items()} | {"random": 0.0}
    results["latency_vs_grid"] = latency_vs_grid(first_level, scorers, cfg.latency_grids) if first_level is not None else {}
    results["sample_locmaps"] = sample_maps
    results["thresholds"] = [threshold_key(*th) for th in ths]
    return results
