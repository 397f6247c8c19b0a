"""ActLoc's inputs: a torch Dataset over one version and split yielding model-ready samples, and the same
featurisation for inference (voxel subsampling, rotation, the visibility input, collate). The model side owns it:
storage keeps the readers it builds on, and a new input idea changes this file, not storage.

Per sample (one waypoint at one sparsity level), as the released model's inputs (docs/architecture.md): landmarks with
reprojection error < 0.5 px, shifted by -x (translation only), cropped to |dx|,|dy| <= 4 m,
|dz| <= 2 m, features [xyz, rgb/255]; all map cameras of that level, features [C - x, qw, qx, qy, qz];
the error grids and the binary labels at the chosen threshold. Scenes are read lazily and cached.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path

import numba
import numpy as np
import torch

from pipeline.contract import HEADLINE_THRESHOLD, MAX_REPROJ_ERROR_PX, success
from pipeline.errors import InputError
from pipeline.frustum import frustum_counts
from pipeline.geometry import VIEW_RANGE_M, Grid, Intrinsics
from storage.reader import ShardArrays
from storage.versions import Version, open_version

from . import observations as O
from .observations import BIAS_TERMS, TRACK_FEATURES


@dataclass(frozen=True)
class SampleConfig:
    threshold: tuple[float, float] = HEADLINE_THRESHOLD
    levels: tuple[int, ...] = (0,)  # sparsity levels to draw samples from (sparsified maps as augmentation)
    max_reproj_error_px: float = MAX_REPROJ_ERROR_PX
    crop_half_extent_m: tuple[float, float, float] = (4.0, 4.0, 2.0)
    max_landmarks: int | None = None  # cap per sample, seeded per sample
    subsample: str = "voxel"  # voxel: one landmark per occupied voxel, the voxel as small as the cap allows; random: a subset
    max_cameras: int | None = None  # the nearest map cameras to the waypoint (the camera stream grows with the map)
    rotate: bool = False  # exact augmentation: the map turned about the vertical through the waypoint by k grid columns
    density: bool = False  # a 7th landmark feature: how many landmarks of the crop the kept one stands for (log2 / 8)
    visibility: bool = False  # a (rows, cols) input: how many landmarks each cell's view holds (visibility_input)
    # two more landmark features: its reprojection error (/ the filter's bound) and its track length (log2 / 8): how far
    # the map trusts it, which SfM knows and the positions alone do not say
    reliability: bool = False
    redraw: bool = False  # training: a new subsample per sample each epoch (else every epoch sees the same one)
    # the map's tracks (model.observations): per landmark token TRACK_FEATURES (from where the map saw it, against the
    # query's ray and distance; hidden or not), and per cell the `matchable` counts (matchable_input) beside the count
    tracks: bool = False
    matchable: bool = False
    seed: int = 0


def rotate_map(xyz: np.ndarray, center: np.ndarray, q_wxyz: np.ndarray, x: np.ndarray, theta_deg: float) -> tuple[np.ndarray, ...]:
    """Landmarks and cameras (centres, cam_from_world quaternions) of the world turned by ``theta_deg`` about the
    vertical axis through ``x``. Turning by k yaw columns is a true sample of a turned world: its LocMap at ``x`` is
    this one's with the yaw columns rolled by k (a camera at x looking at yaw+theta sees what it saw at yaw)."""
    from scipy.spatial.transform import Rotation

    x = np.asarray(x, np.float64)
    Rz = Rotation.from_euler("z", theta_deg, degrees=True)
    xyz2 = Rz.apply(np.asarray(xyz, np.float64) - x) + x
    c2 = Rz.apply(np.asarray(center, np.float64) - x) + x
    q = np.asarray(q_wxyz, np.float64).reshape(-1, 4)
    q2 = (Rotation.from_quat(q[:, [1, 2, 3, 0]]) * Rz.inv()).as_quat()[:, [3, 0, 1, 2]] if len(q) else q
    q2 = q2 * np.where(q2[:, :1] < 0, -1.0, 1.0)  # w >= 0, as stored
    return xyz2.astype(np.asarray(xyz).dtype), c2.astype(np.asarray(center).dtype), q2.astype(np.asarray(q_wxyz).dtype)


def turned_crop_candidates(xyz: np.ndarray, x: np.ndarray, half: tuple[float, float, float], among: np.ndarray | None = None) -> np.ndarray:
    """Mask of the landmarks that can fall in the crop around x once the map turns about x's vertical (within the
    box's circumscribed cylinder, with a millimetre for rounding): turning only these gives the crop of turning all,
    in the same order, at a fraction of the cost. ``among``: indices to test; then those of them that can, in order."""
    r = float(np.hypot(half[0], half[1])) + 1e-3
    pts = np.ascontiguousarray(np.asarray(xyz).reshape(-1, 3))
    idx = np.arange(len(pts)) if among is None else np.asarray(among, np.int64)
    kept = _in_cylinder(pts, idx, np.asarray(x, np.float64).reshape(3), r * r, float(half[2]) + 1e-3)
    if among is not None:
        return kept
    mask = np.zeros(len(pts), bool)
    mask[kept] = True
    return mask


@numba.njit(cache=True, nogil=True)
def _in_cylinder(xyz, idx, x, r2, hz):
    out, n = np.empty(len(idx), np.int64), 0
    for k in range(len(idx)):
        i = idx[k]
        a, b, c = float(xyz[i, 0]) - x[0], float(xyz[i, 1]) - x[1], float(xyz[i, 2]) - x[2]
        if a * a + b * b <= r2 and abs(c) <= hz:
            out[n], n = i, n + 1
    return out[:n]


def voxel_subsample(xyz: np.ndarray, cap: int, rng: np.random.Generator, start_m: float = 0.05, grow: float = 1.25) -> np.ndarray:
    """Indices of at most ``cap`` landmarks spread over space: a random one per voxel of the finest grid that fits."""
    return voxel_subsample_counts(xyz, cap, rng, start_m, grow)[0]


def voxel_subsample_counts(xyz: np.ndarray, cap: int, rng: np.random.Generator, start_m: float = 0.05, grow: float = 1.25):
    """``voxel_subsample`` and, per kept landmark, how many landmarks its voxel holds (what a cap hides from the model:
    how densely mapped each direction is, the signal max-visibility counts)."""
    if len(xyz) <= cap:
        return np.arange(len(xyz)), np.ones(len(xyz), np.int64)
    perm = rng.permutation(len(xyz))
    p = np.ascontiguousarray(xyz[perm] - xyz.min(axis=0))
    size = start_m
    while True:
        # the voxel keys in p's dtype (a float32 crop divides in float32), counted until the cap is passed
        first, counts = _voxels(p, p.dtype.type(size), cap)
        if len(first) <= cap:
            order = np.argsort(perm[first])
            return perm[first][order], counts[order]
        size *= grow


@numba.njit(cache=True, nogil=True)
def _voxels(p: np.ndarray, size, cap: int):
    """The first point (in p's order) of each occupied voxel of edge ``size`` and how many points it holds; stops at
    cap + 1 voxels (the size is too fine: only the count matters). The voxels seen so far sit in an open-addressing
    table of at least 4 (cap + 1) slots, which the early stop keeps small."""
    bits = 2
    while (1 << bits) < 4 * (cap + 1):
        bits += 1
    mask = (1 << bits) - 1
    keys, slot = np.full(1 << bits, -1, np.int64), np.empty(1 << bits, np.int64)
    first, counts, found = np.empty(cap + 1, np.int64), np.zeros(cap + 1, np.int64), 0
    for i in range(len(p)):
        k0, k1, k2 = int(math.floor(p[i, 0] / size)), int(math.floor(p[i, 1] / size)), int(math.floor(p[i, 2] / size))
        key = (k0 << 42) | (k1 << 21) | k2  # >= 0 (p is offset from its minimum); < 2^21 voxels per axis for any crop of 8 m
        h = ((key * 0x9E3779B97F4A7C15) >> (64 - bits)) & mask  # Fibonacci hashing
        while keys[h] != -1 and keys[h] != key:
            h = (h + 1) & mask
        if keys[h] == key:
            counts[slot[h]] += 1
            continue
        if found > cap:
            return first, counts
        keys[h], slot[h], first[found], counts[found] = key, found, i, 1
        found += 1
    return first[:found], counts[:found]


def _crop(xyz: np.ndarray, err: np.ndarray, x: np.ndarray, half: np.ndarray, max_err) -> np.ndarray:
    """Indices of the landmarks within ``half`` of x on every axis and under the error bound, in one pass (the float32
    offsets and comparisons numpy would make)."""
    xyz = np.ascontiguousarray(np.asarray(xyz).reshape(-1, 3))
    err = np.ascontiguousarray(err)
    return _crop_kernel(xyz, err, np.asarray(x, np.float32), half, err.dtype.type(max_err))


@numba.njit(cache=True, nogil=True)
def _crop_kernel(xyz, err, x, half, max_err):
    out, n = np.empty(len(xyz), np.int64), 0
    for i in range(len(xyz)):
        if not err[i] < max_err:
            continue
        inside = True
        for a in range(3):
            if not abs(np.float32(xyz[i, a]) - x[a]) <= half[a]:
                inside = False
                break
        if inside:
            out[n], n = i, n + 1
    return out[:n]


def landmark_features(cfg: SampleConfig) -> int:
    """Features per landmark token: offset xyz and RGB, then density, then reliability (error, track length)."""
    return 6 + int(cfg.density) + 2 * int(cfg.reliability) + len(TRACK_FEATURES) * int(cfg.tracks)


def bias_columns(cfg: SampleConfig) -> tuple[int, ...]:
    """Where the attention bias's per-landmark terms (model.observations.BIAS_TERMS) sit among a token's features."""
    if not cfg.tracks:
        return ()
    first = landmark_features(replace(cfg, tracks=False))  # the track features come last
    return tuple(first + TRACK_FEATURES.index(t) for t in BIAS_TERMS)


def model_inputs(xyz, rgb, err, cam_center, cam_q, x, cfg: SampleConfig = SampleConfig(), rng: np.random.Generator | None = None, track=None, tracks_of=None):
    """Landmark (n, ``landmark_features(cfg)``) and camera (m, 7) features for waypoint x, float32; ``track``: the
    landmarks' track lengths, needed with ``cfg.reliability``; ``tracks_of``: indices into ``xyz`` -> their
    ``TRACK_FEATURES`` (``WaypointTracks.features``), needed with ``cfg.tracks``."""
    idx = _crop(xyz, np.asarray(err), x, np.asarray(cfg.crop_half_extent_m, np.float32), cfg.max_reproj_error_px)
    off = np.asarray(xyz)[idx].astype(np.float32) - np.asarray(x, np.float32)
    counts = np.ones(len(idx))
    if cfg.max_landmarks is not None and len(idx) > cfg.max_landmarks:
        rng = rng or np.random.default_rng(0)
        if cfg.subsample == "voxel":
            kept, counts = voxel_subsample_counts(off, cfg.max_landmarks, rng)
            idx, off = idx[kept], off[kept]
        else:
            counts = np.full(cfg.max_landmarks, len(idx) / cfg.max_landmarks)
            pick = np.sort(rng.choice(len(idx), cfg.max_landmarks, replace=False))
            idx, off = idx[pick], off[pick]
    feats = [off, np.asarray(rgb, np.float32)[idx] / 255.0]
    if cfg.density:
        feats.append((np.log2(counts) / 8.0).astype(np.float32)[:, None])
    if cfg.reliability:
        if track is None:
            raise ValueError("reliability features need the landmarks' track lengths")
        rel_err = np.asarray(err, np.float32)[idx] / np.float32(cfg.max_reproj_error_px)
        feats += [rel_err[:, None], (np.log2(np.maximum(np.asarray(track, np.float32)[idx], 1.0)) / 8.0)[:, None]]
    if cfg.tracks:
        if tracks_of is None:
            raise ValueError("track features need the map's tracks")
        feats.append(tracks_of(idx))
    lm = np.concatenate(feats, axis=1)
    dc, q = np.asarray(cam_center, np.float32) - np.asarray(x, np.float32), np.asarray(cam_q, np.float32)
    if cfg.max_cameras is not None and len(dc) > cfg.max_cameras:
        near = np.sort(np.argpartition(np.einsum("ij,ij->i", dc, dc), cfg.max_cameras - 1)[: cfg.max_cameras])
        dc, q = dc[near], q[near]
    cams = np.concatenate([dc, q], axis=1)
    return lm.astype(np.float32), cams.astype(np.float32)


VISIBILITY_SCALE = 8.0  # log1p(count) / 8: ~1 at 3000 landmarks in view


def visibility_input(xyz, err, x, grid: Grid, K: Intrinsics, cfg: SampleConfig = SampleConfig(), threads: int | None = None) -> np.ndarray:
    """(rows, cols) float32, log1p(landmarks in each cell's image within 8 m) / 8, over every landmark that passes the
    reprojection filter (not only the capped tokens): the density in each direction that the 128-landmark cap hides
    from the token streams, and exactly what the max-visibility baseline scores from the same landmarks. ``threads``:
    to count on (default: the cores torch may use)."""
    keep = np.asarray(err) < cfg.max_reproj_error_px
    counts = frustum_counts(xyz, x, grid, K, keep=keep, threads=threads or torch.get_num_threads())
    return (np.log1p(counts) / VISIBILITY_SCALE).astype(np.float32)


REACH_SLACK_M = 0.01  # past the farthest a waypoint's input reads: rounding never drops a landmark on the edge


def reach(xyz: np.ndarray, x: np.ndarray, cfg: SampleConfig = SampleConfig()) -> np.ndarray:
    """Ascending indices of the landmarks any of a waypoint's inputs can read: within the view range (the visibility
    and `matchable` counts, the z-buffer) or the crop's corners (the tokens, turned or not). Each input computed from
    these alone is the one computed from the whole map, bit for bit; on a large map it costs a fraction."""
    radius = max(VIEW_RANGE_M, math.hypot(*cfg.crop_half_extent_m)) + REACH_SLACK_M
    return O.in_range(xyz, x, radius)


@dataclass(frozen=True)
class MapTracks:
    """A map level's tracks and its landmarks' footprints (the z-buffer's patches): made once per map, read by every
    waypoint's track inputs. Indices are into the level's landmark and camera arrays."""

    obs: O.Observations
    foot: np.ndarray

    @classmethod
    def of(cls, xyz: np.ndarray, obs: O.Observations) -> MapTracks:
        return cls(obs, O.footprints(np.asarray(xyz, np.float64)))


@dataclass(frozen=True)
class WaypointTracks:
    """One waypoint's view of a map's tracks: which landmarks no nearer one hides from it (computed once), the token
    features of any of them, and the per-cell `matchable` counts."""

    xyz: np.ndarray
    center: np.ndarray
    tracks: MapTracks
    x: np.ndarray
    visible: np.ndarray
    reach: np.ndarray  # the landmarks within the view range (``reach``): no other is visible or counted

    @classmethod
    def at(cls, xyz, center, tracks: MapTracks, x, near: np.ndarray | None = None) -> WaypointTracks:
        """``near``: the waypoint's ``reach`` when known (any superset of the landmarks in view range does)."""
        x = np.asarray(x, np.float64)
        near = reach(xyz, x) if near is None else np.asarray(near, np.int64)
        visible = np.zeros(len(xyz), bool)
        visible[near] = O.unoccluded(np.asarray(xyz)[near], x, tracks.foot[near])
        return cls(xyz, center, tracks, x, visible, near)

    def features(self, idx: np.ndarray) -> np.ndarray:
        return O.track_features(self.xyz, self.center, self.tracks.obs, idx, self.x, self.visible)

    def grids(self, err, grid: Grid, K: Intrinsics, cfg: SampleConfig) -> np.ndarray:
        """(3, rows, cols) float32, log1p counts / 8 per cell of the landmarks in view (past the error filter) that a map
        camera observed from a similar ray and distance (`matchable`'s parameters), that no nearer landmark hides, and
        both: the `matchable` score as a per-cell input, beside the visibility input's plain count."""
        r = self.reach
        keep = np.asarray(err)[r] < cfg.max_reproj_error_px
        like = O.seen_like(self.xyz, self.center, self.tracks.obs, self.x, O.MATCHABLE["max_angle_deg"], O.MATCHABLE["max_ratio"], among=r) & keep
        vis, near = self.visible[r] & keep, np.asarray(self.xyz)[r]
        threads = torch.get_num_threads()
        # each mask holds a few thousand of the map's landmarks (those within view range): counting the copy is faster
        counts = [frustum_counts(near[m], self.x, grid, K, threads=threads) for m in (like, vis, like & vis)]
        return (np.log1p(np.stack(counts)) / VISIBILITY_SCALE).astype(np.float32)


def view_camera(mcfg) -> tuple[Grid, Intrinsics]:
    """The grid and camera a model (its ActLocConfig) scores, for the inputs it reads (the visibility input needs both)."""
    cam = Intrinsics(*mcfg.camera) if mcfg.camera else Intrinsics()
    return Grid(mcfg.rows, mcfg.cols), cam


def inference_item(
    xyz, rgb, err, cam_center, cam_q, x, cfg: SampleConfig, rng, grid: Grid | None = None, K: Intrinsics | None = None, track=None, tracks_of=None
) -> dict:
    """One waypoint's model inputs as tensors, for ``collate``; the grid and camera are needed with ``cfg.visibility``."""
    lm, cams = model_inputs(xyz, rgb, err, cam_center, cam_q, x, cfg, rng, track, tracks_of)
    item = {"landmarks": torch.from_numpy(lm), "cameras": torch.from_numpy(cams)}
    if cfg.visibility:
        item["visibility"] = torch.from_numpy(visibility_input(xyz, err, x, grid, K, cfg))
    return item


class VersionDataset(torch.utils.data.Dataset):
    """Samples of one split of a published version: (scene, waypoint, level) triples."""

    def __init__(self, root: Path, version: str | Version, split: str = "train", cfg: SampleConfig = SampleConfig(), cache_scenes: int = 8):
        """``version``: a name under ``root``, or a ``Version`` already open (the training's train and val sets share one)."""
        v = version if isinstance(version, Version) else open_version(Path(root), version)
        self.root, self.cfg, self.cache_scenes = v.root, cfg, cache_scenes
        if split not in v.splits:
            raise InputError(f"split {split}", f"is not in version {v.name!r} (has {sorted(v.splits)})", "Use train, val or test.")
        self.shards = v.shards(split)
        self.items: list[tuple[int, int, int]] = []
        for k, d in enumerate(self.shards):
            a = ShardArrays(d)
            missing = set(cfg.levels) - set(a.levels)
            if missing:
                raise InputError(
                    d, f"has no labels at sparsity levels {sorted(missing)} (has {a.levels})", "Ask for levels the version was built with (--levels)."
                )
            self.items += [(k, w, lvl) for w in range(a.n_waypoints) for lvl in cfg.levels]
        self._cache: OrderedDict[int, ShardArrays] = OrderedDict()
        self._visibility: dict[tuple[int, int, int], np.ndarray] = {}  # per sample, unturned: the costliest input to make
        self._matchable: dict[tuple[int, int, int], np.ndarray] = {}  # the same for the per-cell matchable counts
        self._tracks: OrderedDict[tuple[int, int], MapTracks] = OrderedDict()  # per (shard, level), as many as scenes cached
        self._epoch = 0

    @property
    def camera(self) -> Intrinsics:
        """The label views' camera, the same in every shard (a LocMap is defined for one camera)."""
        cams = {ShardArrays(d).intrinsics for d in self.shards}
        if len(cams) != 1:
            raise InputError(
                "the split", f"mixes shards labelled with {len(cams)} different cameras: {sorted(map(str, cams))}", "Train on a version of one camera."
            )
        return cams.pop()

    def set_epoch(self, epoch: int) -> None:
        """With ``rotate``: a new turn per sample each epoch; with ``redraw``: a new subsample (seeded: the same run
        draws the same)."""
        self._epoch = epoch

    def __len__(self) -> int:
        return len(self.items)

    def _scene(self, k: int) -> ShardArrays:
        if k in self._cache:
            self._cache.move_to_end(k)
        else:
            self._cache[k] = ShardArrays(self.shards[k])
            while len(self._cache) > self.cache_scenes:
                self._cache.popitem(last=False)
        return self._cache[k]

    def _map_tracks(self, k: int, lvl: int, s: ShardArrays, li: np.ndarray, ci: np.ndarray) -> MapTracks:
        if (k, lvl) not in self._tracks:
            from pipeline.maps.observations import restrict

            obs = O.Observations(*restrict(*s.observations, li, ci, len(s.xyz), len(s.center)))
            self._tracks[(k, lvl)] = MapTracks.of(s.xyz[li], obs)
            while len(self._tracks) > self.cache_scenes * max(len(self.cfg.levels), 1):
                self._tracks.popitem(last=False)
        return self._tracks[(k, lvl)]

    def __getitem__(self, i: int) -> dict:
        k, w, lvl = self.items[i]
        s = self._scene(k)
        li, ci = s.subsets(lvl)
        x = s.waypoints[w]
        # the z-buffer over the level's landmarks, only when something reads it: the matchable grids are cached per sample
        needs = self.cfg.tracks or (self.cfg.matchable and (k, w, lvl) not in self._matchable)
        wt = WaypointTracks.at(s.xyz[li], s.center[ci], self._map_tracks(k, lvl, s, li, ci), x) if needs else None
        rng = np.random.default_rng([self.cfg.seed, k, w, lvl, *([self._epoch] if self.cfg.redraw else [])])
        xyz, center, q = s.xyz[li], s.center[ci], s.q[ci]
        t, r, status = s.locmap_errors(lvl, w) + (s.locmap_status(lvl, w),)
        shift = 0
        if self.cfg.rotate:  # a turn per sample and epoch, seeded
            shift = int(np.random.default_rng([self.cfg.seed, k, w, lvl, self._epoch]).integers(t.shape[1]))
            xyz, center, q = rotate_map(xyz, center, q, x, shift * 360.0 / t.shape[1])
            t, r, status = (np.roll(a, shift, axis=1) for a in (t, r, status))
        # the track features do not change with a turn of the world: read from the unturned map, same landmark order
        lm, cams = model_inputs(xyz, s.rgb[li], s.err[li], center, q, x, self.cfg, rng, s.track_len[li] if self.cfg.reliability else None,
                                wt.features if self.cfg.tracks else None)  # fmt: skip
        extra = {}
        if self.cfg.matchable:
            if (k, w, lvl) not in self._matchable:
                self._matchable[(k, w, lvl)] = wt.grids(s.err[li], s.grid, s.intrinsics, self.cfg)
            extra["matchable"] = torch.from_numpy(np.roll(self._matchable[(k, w, lvl)], shift, axis=2))
        if self.cfg.visibility:
            if (k, w, lvl) not in self._visibility:
                self._visibility[(k, w, lvl)] = visibility_input(s.xyz[li], s.err[li], x, s.grid, s.intrinsics, self.cfg)
            extra["visibility"] = torch.from_numpy(np.roll(self._visibility[(k, w, lvl)], shift, axis=1))
        return extra | {
            "landmarks": torch.from_numpy(lm),
            "cameras": torch.from_numpy(cams),
            "waypoint": torch.from_numpy(x.astype(np.float32)),
            "t_err": torch.from_numpy(t),
            "r_err": torch.from_numpy(r),
            "label": torch.from_numpy(success(t, r, *self.cfg.threshold)),
            "status": torch.from_numpy(status.astype(np.int64)),
            "scene_id": s.scene_id,
            "waypoint_index": w,
            "level": lvl,
            "yaw_shift": shift,  # columns the sample's world was turned by (0 without rotate)
        }


def _pad(seqs: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    n = max(max(len(s) for s in seqs), 1)
    out = torch.zeros(len(seqs), n, seqs[0].shape[1])
    mask = torch.zeros(len(seqs), n, dtype=torch.bool)
    for b, s in enumerate(seqs):
        out[b, : len(s)] = s
        mask[b, : len(s)] = True
    return out, mask


def collate(batch: list[dict]) -> dict:
    """Pad landmarks and cameras to the longest in the batch; masks are True on real entries. Other keys are stacked
    (tensors) or listed, when present (inference batches carry only the inputs)."""
    lm, lm_mask = _pad([b["landmarks"] for b in batch])
    cams, cam_mask = _pad([b["cameras"] for b in batch])
    out = {"landmarks": lm, "landmark_mask": lm_mask, "cameras": cams, "camera_mask": cam_mask}
    for k in ("visibility", "matchable", "waypoint", "t_err", "r_err", "label", "status"):
        if k in batch[0]:
            out[k] = torch.stack([b[k] for b in batch])
    for k in ("scene_id", "waypoint_index", "level"):
        if k in batch[0]:
            out[k] = [b[k] for b in batch]
    return out
