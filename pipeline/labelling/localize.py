"""Localize one image against a map: SIFT (as the map: features.Extractor over the map's features.json), direct 2D-3D matching to the landmarks'
descriptors on torch (the same code runs on a GPU), then PnP + LO-RANSAC + refinement in pycolmap.

Global localization: every landmark of the map is a candidate; the ground-truth position is used
only to compute the error afterwards, never to pre-select landmarks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap
import torch

from pipeline.contract import STATUS_FEW_MATCHES, STATUS_OK, STATUS_PNP_FAILED
from pipeline.geometry import Intrinsics, camera_center, rotation_error_deg
from pipeline.maps.map_files import load_landmarks


@dataclass(frozen=True)
class LocalizeConfig:
    ratio: float = 0.85  # Lowe ratio test between the two nearest landmarks
    clusters: int = 0  # inverted-file coarse clusters over landmark descriptors; 0: cluster_scale x sqrt(N)
    cluster_scale: float = 0.25  # with 2 probes: 98 % of exact search's matches (sqrt(N) x 4 probes: 99 %) at 2/3 of its cost
    probes: int = 2  # clusters searched per query descriptor; 0: exact brute force over all landmarks
    min_matches: int = 12  # fewer 2D-3D matches: no PnP attempt
    min_inliers: int = 12  # fewer PnP inliers: a failure
    ransac_max_error_px: float = 8.0
    ransac_max_trials: int = 1000  # failures (few inliers) would otherwise run 10k trials each
    device: str = "auto"  # auto: CUDA if present
    seed: int = 0


@dataclass
class Result:
    status: str
    n_features: int
    n_matches: int
    n_inliers: int
    R: np.ndarray | None = None  # estimated cam_from_world
    t: np.ndarray | None = None


class MapIndex:
    """A map's landmarks ready for matching: xyz and descriptors on a torch device, with an inverted file.

    Brute-force matching costs N x 128 multiply-adds per query feature (1.5 GFLOP per image on a
    20k-landmark map, more than SIFT itself on a CPU); the inverted file (k-means over landmark
    descriptors, a few nearest clusters searched per query) cuts that by ~20x at a small loss of recall.
    """

    def __init__(
        self,
        xyz: np.ndarray,
        descriptors: np.ndarray,
        intrinsics: Intrinsics,
        device: str = "auto",
        clusters: int = 0,
        seed: int = 0,
        cluster_scale: float = LocalizeConfig.cluster_scale,
    ):
        dev = "cuda" if device == "auto" and torch.cuda.is_available() else ("cpu" if device == "auto" else device)
        self.device = torch.device(dev)
        self.xyz = np.asarray(xyz, np.float64)
        self.desc = torch.as_tensor(np.asarray(descriptors, np.float32), device=self.device)
        self.camera = pycolmap.Camera(model="PINHOLE", width=intrinsics.width, height=intrinsics.height, params=intrinsics.colmap_params())
        n = len(self.xyz)
        self.n_clusters = min(clusters or max(1, int(cluster_scale * np.sqrt(n))), max(n, 1))
        self._build_ivf(seed)

    def _build_ivf(self, seed: int, iters: int = 8) -> None:
        g = torch.Generator(device="cpu").manual_seed(seed)
        D = self.desc
        if len(D) == 0:
            self.centroids, self.order, self.offsets = D[:0], torch.zeros(0, dtype=torch.long), [0]
            return
        C = D[torch.randperm(len(D), generator=g)[: self.n_clusters].to(self.device)].clone()
        for _ in range(iters):  # spherical k-means
            assign = (D @ C.T).argmax(1)
            sums = torch.zeros_like(C).index_add_(0, assign, D)
            C = torch.nn.functional.normalize(torch.where(sums.norm(dim=1, keepdim=True) > 0, sums, C), dim=1)
        assign = (D @ C.T).argmax(1)
        self.centroids = C
        self.order = torch.argsort(assign)  # landmarks grouped by cluster
        counts = torch.bincount(assign, minlength=len(C)).cpu().numpy()
        self.offsets = np.concatenate([[0], np.cumsum(counts)]).tolist()
        self.sorted_desc = D[self.order]

    @classmethod
    def load(
        cls, map_dir: Path, intrinsics: Intrinsics, device: str = "auto", clusters: int = 0, cluster_scale: float = LocalizeConfig.cluster_scale
    ) -> MapIndex:
        lm = load_landmarks(map_dir)
        return cls(lm["xyz"], lm["descriptor"], intrinsics, device, clusters, cluster_scale=cluster_scale)

    def __len__(self) -> int:
        return len(self.xyz)

    @torch.inference_mode()  # no autograd bookkeeping: ~7 % of a match, whose cost is per-op overhead
    def match(self, desc: np.ndarray, ratio: float, probes: int = 4) -> tuple[np.ndarray, np.ndarray]:
        """Indices (query, landmark) of nearest-neighbour matches passing the ratio test."""
        if len(desc) == 0 or len(self) < 2:
            return np.zeros(0, int), np.zeros(0, int)
        q = torch.as_tensor(desc, device=self.device)
        if probes <= 0 or probes >= self.n_clusters:
            top, idx = (q @ self.desc.T).topk(2, dim=1)
        else:
            top, idx = self._search_ivf(q, probes)
        d = torch.sqrt(torch.clamp(2 - 2 * top, min=0))
        ok = (d[:, 0] < ratio * d[:, 1]) & (idx[:, 0] >= 0)
        qi = torch.nonzero(ok).squeeze(1)
        return qi.cpu().numpy(), idx[qi, 0].cpu().numpy()

    def match_many(self, descs: list[np.ndarray], ratio: float, probes: int = 4, max_queries: int = 16384) -> list[tuple[np.ndarray, np.ndarray]]:
        """``match`` for each of many images, the same matches: the images' features are searched together (up to
        ``max_queries`` at a time), so the search's per-call and per-cluster overhead is paid once per batch."""
        out: list[tuple[np.ndarray, np.ndarray]] = []
        start = 0
        while start < len(descs):
            stop, n = start + 1, len(descs[start])
            while stop < len(descs) and n + len(descs[stop]) <= max_queries:
                n += len(descs[stop])
                stop += 1
            part = descs[start:stop]
            first = np.cumsum([0] + [len(d) for d in part])
            qi, li = self.match(np.concatenate(part), ratio, probes) if first[-1] else (np.zeros(0, int), np.zeros(0, int))
            cut = np.searchsorted(qi, first)  # qi is ascending
            out += [(qi[a:b] - first[k], li[a:b]) for k, (a, b) in enumerate(zip(cut[:-1], cut[1:], strict=True))]
            start = stop
        return out

    def _search_ivf(self, q: torch.Tensor, probes: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Top-2 similarities among the landmarks of each query's ``probes`` nearest clusters.

        The (query, cluster) pairs are sorted by cluster so that each cluster costs one small matmul over a
        contiguous slice; the loop body is kept to slices, since its per-cluster overhead is the cost.
        """
        m = len(q)
        probe = (q @ self.centroids.T).topk(probes, dim=1).indices.reshape(-1)  # (m * probes,)
        order = torch.argsort(probe)
        Q = q.index_select(0, order // probes)  # queries in cluster order
        clusters, counts = torch.unique_consecutive(probe[order], return_counts=True)
        vals = torch.full((m * probes, 2), -2.0, device=self.device)
        local = torch.zeros((m * probes, 2), dtype=torch.long, device=self.device)
        start, offsets, lo_of_row = 0, self.offsets, []
        for c, n in zip(clusters.tolist(), counts.tolist(), strict=True):
            lo, hi = offsets[c], offsets[c + 1]
            lo_of_row.append((lo, n))
            k = min(2, hi - lo)
            if k:
                v, i = (Q[start : start + n] @ self.sorted_desc[lo:hi].T).topk(k, dim=1)
                vals[start : start + n, :k], local[start : start + n, :k] = v, i
            start += n
        base = torch.repeat_interleave(torch.tensor([lo for lo, _ in lo_of_row]), torch.tensor([n for _, n in lo_of_row])).to(self.device)
        idxs = torch.where(vals > -2.0, self.order[(local + base[:, None]).clamp_max(len(self.order) - 1)], -1)
        # back to query order: each query has probes x 2 candidates
        V = torch.empty_like(vals)
        V[order] = vals
        Ix = torch.empty_like(idxs)
        Ix[order] = idxs
        V, Ix = V.reshape(m, 2 * probes), Ix.reshape(m, 2 * probes)
        top, j = V.topk(2, dim=1)
        return top, Ix.gather(1, j)


def solve_pnp(index: MapIndex, kp: np.ndarray, qi: np.ndarray, li: np.ndarray, cfg: LocalizeConfig) -> Result:
    """PnP + LO-RANSAC + refinement on the 2D-3D matches, with the known camera held fixed."""
    if len(qi) < cfg.min_matches:
        return Result(STATUS_FEW_MATCHES, len(kp), len(qi), 0)
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = cfg.ransac_max_error_px
    est.ransac.max_num_trials = cfg.ransac_max_trials
    est.ransac.random_seed = cfg.seed
    ret = pycolmap.estimate_and_refine_absolute_pose(kp[qi], index.xyz[li], index.camera, est)
    if ret is None or ret["num_inliers"] < cfg.min_inliers:
        return Result(STATUS_PNP_FAILED, len(kp), len(qi), 0 if ret is None else int(ret["num_inliers"]))
    T = ret["cam_from_world"]
    return Result(STATUS_OK, len(kp), len(qi), int(ret["num_inliers"]), T.rotation.matrix(), np.asarray(T.translation))


def localize(index: MapIndex, kp: np.ndarray, desc: np.ndarray, cfg: LocalizeConfig) -> Result:
    qi, li = index.match(desc, cfg.ratio, cfg.probes)
    return solve_pnp(index, kp, qi, li, cfg)


def pose_errors(res: Result, R_gt: np.ndarray, t_gt: np.ndarray) -> tuple[float, float]:
    """Translation (m) and rotation (deg) error; NaN for a failed localization."""
    if res.status != STATUS_OK:
        return float("nan"), float("nan")
    dt = float(np.linalg.norm(camera_center(res.R, res.t) - camera_center(R_gt, t_gt)))
    return dt, rotation_error_deg(res.R, R_gt)
