"""Local features of maps and queries: one SIFT, one set of options, written beside every map.

Localizing a query against a map is meaningful only if both were described by the same extractor
with the same options, so the map folder records them (``features.json``) and localization reads
them from there instead of taking its own.

Two backends, both RootSIFT on the 2x-upsampled image (COLMAP's and OpenCV's defaults):
  opencv   OpenCV's SIFT, several times faster than COLMAP's on a CPU (`python -m benchmarks.build_profile` times both);
  colmap   COLMAP's SIFT (pycolmap), the extractor of maps built before features.json existed.
Keypoints are returned in COLMAP's pixel convention (the top-left pixel's centre is (0.5, 0.5)).
"""

from __future__ import annotations

import json
import os
import threading
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass
from pathlib import Path

import cv2
import numpy as np
import pycolmap

from pipeline.errors import InputError
from pipeline.geometry import Intrinsics
from pipeline.malloc import keep_freed_memory

from .map_files import DESCRIPTOR_DIM

EXTRACTORS = ("opencv", "colmap")
FILE = "features.json"


@dataclass(frozen=True)
class FeatureConfig:
    extractor: str = "opencv"
    max_features: int = 4096
    # COLMAP's DoG peak threshold (OpenCV's contrastThreshold is 6x this: 3 layers, /2). Below COLMAP's 0.0067 to
    # find features on weak texture; 0.006 rather than 0.004 since SIFT is most of a label's cost (benchmarks.labels:
    # 11 % less worker time, the success points it costs won back by the triangulated map's two-view tracks).
    peak_threshold: float = 0.006

    def check(self) -> FeatureConfig:
        if self.extractor not in EXTRACTORS:
            raise InputError("map.sfm.extractor", f"is {self.extractor!r}", f"Use one of {', '.join(EXTRACTORS)}.")
        return self


LEGACY = FeatureConfig(extractor="colmap", peak_threshold=0.004)  # maps written before features.json


def colmap_sift_options(cfg: FeatureConfig, num_threads: int = -1) -> pycolmap.FeatureExtractionOptions:
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = num_threads
    opts.sift.max_num_features = cfg.max_features
    opts.sift.peak_threshold = cfg.peak_threshold
    return opts


def root_sift_u8(desc: np.ndarray) -> np.ndarray:
    """OpenCV SIFT descriptors -> RootSIFT quantised as COLMAP stores them (512 x the unit vector, clipped to 255)."""
    d = np.asarray(desc, np.float32)  # OpenCV's (uint8 or float): 512 x the clipped unit SIFT vector
    d = np.sqrt(d / np.maximum(d.sum(1, keepdims=True), 1e-12))
    return np.clip(np.round(512.0 * d), 0, 255).astype(np.uint8)


def unit(desc: np.ndarray) -> np.ndarray:
    d = np.asarray(desc, np.float32)
    return d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)


class Extractor:
    """SIFT as the map was described. ``extract_gray`` gives keypoints (x, y first) and RootSIFT as the backend
    stores it (OpenCV: uint8 as in a COLMAP database; COLMAP: float); ``extract`` what localization needs."""

    def __init__(self, cfg: FeatureConfig):
        self.cfg = cfg.check()
        if cfg.extractor == "opencv":
            # uint8 descriptors straight from OpenCV: the same features, 10 % faster than float ones
            self._sift = cv2.SIFT_create(cfg.max_features, 3, 6.0 * cfg.peak_threshold, 10.0, 1.6, cv2.CV_8U)
        else:
            with warnings.catch_warnings():  # pycolmap.Sift returns numpy arrays; its successor returns lists
                warnings.simplefilter("ignore", DeprecationWarning)
                self._sift = pycolmap.Sift(colmap_sift_options(cfg, 1), device=pycolmap.Device.cpu)

    def _opencv(self, gray: np.ndarray) -> tuple[tuple, np.ndarray | None]:
        kps, desc = self._sift.detectAndCompute(gray, None)
        return (kps, desc) if desc is not None and kps else ((), None)

    def extract_gray(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.cfg.extractor == "opencv":
            kps, desc = self._opencv(gray)
            if desc is None:
                return np.zeros((0, 4), np.float32), np.zeros((0, DESCRIPTOR_DIM), np.uint8)
            xy = _colmap_xy(kps)
            shape = np.array([(k.size / 2, np.radians(k.angle)) for k in kps], np.float32)
            return np.hstack([xy, shape]), root_sift_u8(desc)
        kp, desc = self._sift.extract(np.ascontiguousarray(gray.astype(np.float32) / 255.0))
        return np.asarray(kp, np.float32), np.asarray(desc, np.float32)  # COLMAP's float RootSIFT

    def describe(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints (m, 2) float32 in COLMAP's pixel convention and RootSIFT as the backend stores it (OpenCV: uint8;
        COLMAP: float): what a query's features are kept as between describing and localizing (``extract`` makes them
        ready to match)."""
        gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
        if self.cfg.extractor == "opencv":  # positions only: no per-keypoint Python loop over scale and angle
            kps, desc = self._opencv(gray)
            if desc is None:
                return np.zeros((0, 2), np.float32), np.zeros((0, DESCRIPTOR_DIM), np.uint8)
            return _colmap_xy(kps), root_sift_u8(desc)
        kp, desc = self.extract_gray(gray)
        return np.ascontiguousarray(kp[:, :2], np.float32), desc

    def extract(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints (m, 2) in COLMAP's pixel convention and L2-normalised float32 descriptors (m, 128), for localization."""
        xy, desc = self.describe(rgb)
        return xy.astype(np.float64), unit(desc)


def _colmap_xy(kps) -> np.ndarray:
    """OpenCV reports positions of its 2x-upsampled octave halved, a quarter pixel short of its pixel-centre convention;
    COLMAP's puts the top-left pixel centre at (0.5, 0.5). Measured on Gaussian blobs at known sub-pixel centres: +0.25
    makes OpenCV's agree with the truth and with COLMAP's SIFT to 0.01 px."""
    return cv2.KeyPoint_convert(kps).astype(np.float32) + np.float32(0.25)


def extract_to_database(database: Path, image_dir: Path, names: list[str], K: Intrinsics, cfg: FeatureConfig, num_threads: int = -1) -> None:
    """Describe the mapping images into a COLMAP database (one shared PINHOLE camera with the known intrinsics)."""
    keep_freed_memory()  # each image's scale space reuses the last one's pages
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "PINHOLE"
    reader.camera_params = ",".join(f"{p:.6f}" for p in K.colmap_params())
    if cfg.extractor == "colmap":
        pycolmap.extract_features(
            database,
            image_dir,
            image_names=names,
            camera_mode=pycolmap.CameraMode.SINGLE,
            reader_options=reader,
            extraction_options=colmap_sift_options(cfg, num_threads),
            device=pycolmap.Device.cpu,
        )
        return
    pycolmap.Database.open(database).close()  # import_images wants an existing database
    pycolmap.import_images(database, image_dir, pycolmap.CameraMode.SINGLE, names, reader)
    threads = num_threads if num_threads > 0 else len(os.sched_getaffinity(0))
    local = threading.local()

    def one(name: str):
        if not hasattr(local, "ex"):
            local.ex = Extractor(cfg)
        ex = local.ex
        gray = cv2.imread(str(Path(image_dir) / name), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise InputError(Path(image_dir) / name, "cannot be read as an image", "Re-run the mapping capture.")
        return name, ex.extract_gray(gray)

    db = pycolmap.Database.open(database)
    try:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        cv2.setNumThreads(1)  # parallel over images instead
        with ThreadPoolExecutor(threads) as pool:  # cv2 releases the GIL
            for name, (kp, desc) in pool.map(one, names):
                db.write_keypoints(ids[name], kp)
                db.write_descriptors(ids[name], pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, desc))
    finally:
        db.close()


def save(map_dir: Path, cfg: FeatureConfig) -> None:
    (Path(map_dir) / FILE).write_text(json.dumps(asdict(cfg)))


def load(map_dir: Path) -> FeatureConfig:
    """The features a map was built with; a map without features.json predates it and used COLMAP's SIFT."""
    f = Path(map_dir) / FILE
    return FeatureConfig(**json.loads(f.read_text())) if f.exists() else LEGACY
