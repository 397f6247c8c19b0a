"""The SfM stage's settings, with their defaults in one place: read by the stage (pipeline.maps.sfm) and by the pair
selection and matching it calls (pipeline.maps.pairs, pipeline.maps.matching), which so need not import the stage."""

from __future__ import annotations

from dataclasses import dataclass

from . import features

MAPPERS = ("incremental", "triangulate", "auto")


@dataclass(frozen=True)
class SfMConfig:
    mapper: str = "triangulate"  # triangulate (known poses) | incremental | auto: incremental, triangulate if its gate fails
    extractor: str = "opencv"  # opencv | colmap: the SIFT of the map and, through features.json, of every query
    pairing: str = "covisibility"  # covisibility (capture poses + depth) | spatial (poses only) | sequential | exhaustive
    spatial_neighbors: int = 24  # per image, for covisibility and spatial pairing
    spatial_max_distance_m: float = 6.0
    min_covisibility: float = 0.03  # fraction of an image's surface points seen by the other
    spatial_max_angle_deg: float = 80.0  # between viewing directions
    sequential_overlap: int = 10
    max_features: int = 4096
    min_pair_inliers: int = 30  # two-view verification (RANSAC); periodic textures give small wrong inlier sets
    min_known_pose_inliers: int = 10  # verification against the known geometry: no model to fit, only to check
    min_pose_inliers: int = 30  # registering an image into the model
    peak_threshold: float = features.FeatureConfig.peak_threshold
    num_threads: int = -1
    seed: int = 0
    # incremental maps
    max_image_error_m: float = 0.05  # registered images whose aligned centre is farther off are dropped from the map
    min_registered_fraction: float = 0.9  # quality gate: kept images / mapping images
    max_align_median_m: float = 0.02  # quality gate
    # triangulated maps (poses are the ground truth: the gate is on what can still go wrong)
    # Keep points seen by only two images. With known poses and matches verified against them, a two-view point is
    # as well placed as a longer track (COLMAP drops them because incremental SfM cannot yet trust their geometry);
    # on benchmarks.labels' map they add 34-36 % landmarks and 1.7 success points at 0.25 m/2 deg (0.3 at 50 % sparsity).
    two_view_tracks: bool = True
    min_landmarks: int = 500
    min_mean_track_length: float = 2.5
    max_mean_reproj_error_px: float = 1.0
    min_image_observations: int = 20  # an image "sees the map" with this many triangulated observations
    min_image_features: int = 100  # images with fewer keypoints look at blank paint: nothing the map could hold
    # Quality gate: share of the images with features that see the map. A broken triangulation (wrong poses or
    # intrinsics, failed matching) leaves nearly none; our procedural homes leave 65-95 % (benchmarks.mapping), homes
    # drawn in Sweet Home 3D 29-46 % (plain paint, catalog textures that repeat every 30-40 cm: the ratio test rightly
    # rejects their matches), and their maps are right (the poses are the ground truth). 20 % tells the two apart.
    min_observed_fraction: float = 0.2

    @property
    def features(self) -> features.FeatureConfig:
        return features.FeatureConfig(self.extractor, self.max_features, self.peak_threshold)
