"""Per-viewpoint localization labels and sparsified maps, on the real 2-room map of the session."""

import json
import subprocess
import sys

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pycolmap
import pytest

from pipeline.contract import STATUS_FEW_MATCHES, STATUS_OK, success
from pipeline.errors import InputError
from pipeline.geometry import Grid, pose_from_view, rotation_from_quat
from pipeline.labelling import labels, sparsify
from pipeline.labelling.labels import SCHEMA, LabelConfig, summarize
from pipeline.labelling.localize import LocalizeConfig, MapIndex, localize, pose_errors
from pipeline.maps import features
from pipeline.maps.capture import load_capture
from pipeline.maps.map_files import check_map
from pipeline.rendering.render import Renderer
from pipeline.scenes.meshes import load_scene

from .conftest import ROOT, actloc

pytestmark = pytest.mark.slow
SMALL = LabelConfig(waypoints=2, grid=Grid(3, 6), workers=1, chunk=1)


@pytest.fixture(scope="module")
def located(small_map):
    out, _ = small_map
    K, views = load_capture(out / "capture")
    return out, K, {v.name: v for v in views}, MapIndex.load(out, K), features.Extractor(features.load(out))


def test_feature_rich_view_localizes_within_centimetres(located):
    out, K, views, index, sift = located
    rec = pycolmap.Reconstruction(out / "colmap")
    best = max(rec.images.values(), key=lambda im: im.num_points3D)  # the mapping view that sees most landmarks
    v = views[best.name]
    R, t = rotation_from_quat(v.qvec), np.array(v.tvec)
    with Renderer(load_scene(out.parent / "scene.glb"), K, samples=0) as r:
        rgb, _ = r.render(R, t)
    res = localize(index, *sift.extract(rgb), LocalizeConfig())
    dt, dr = pose_errors(res, R, t)
    assert res.status == STATUS_OK and res.n_inliers > 50
    assert dt < 0.05 and dr < 0.5


def test_ceiling_and_blank_views_fail_with_a_status(located):
    out, K, views, index, sift = located
    v = next(iter(views.values()))
    with Renderer(load_scene(out.parent / "scene.glb"), K, samples=0) as r:
        rgb, _ = r.render_view(v.position, 0, 89)  # straight at the flat ceiling
    res = localize(index, *sift.extract(rgb), LocalizeConfig())
    assert res.status != STATUS_OK and all(np.isnan(pose_errors(res, np.eye(3), np.zeros(3))))
    blank = np.full((K.height, K.width, 3), 200, np.uint8)  # a blank wall filling the view
    res = localize(index, *sift.extract(blank), LocalizeConfig())
    assert res.status == STATUS_FEW_MATCHES and res.n_matches < 12


def test_matching_many_images_at_once_gives_each_its_own_matches(located):
    out, K, views, index, sift = located
    with Renderer(load_scene(out.parent / "scene.glb"), K, samples=0) as r:
        v = next(iter(views.values()))
        frames = r.render_many([pose_from_view(v.position, yaw, pitch) for yaw in range(-180, 180, 30) for pitch in (-30, 0, 30, 89)])
    descs = [sift.extract(rgb)[1] for rgb, _ in frames]
    descs.insert(3, np.zeros((0, 128), np.float32))  # an image without features keeps its place
    one = [index.match(d, 0.85, 2) for d in descs]
    assert sum(len(q) for q, _ in one) > 500
    for cap in (1, 700, 1 << 20):  # one image per search, a few, all of them
        many = index.match_many(descs, 0.85, 2, max_queries=cap)
        assert len(many) == len(descs)
        for (qa, la), (qb, lb) in zip(one, many, strict=True):
            assert np.array_equal(qa, qb) and np.array_equal(la, lb)


def test_sparsified_map_at_50_percent(small_map, tmp_path):
    out, s = small_map
    sp = sparsify.main(out, 50, tmp_path / "sp50", seed=0)
    assert sp["registered"] == round(0.5 * s["registered"]) or abs(sp["registered"] - 0.5 * s["registered"]) <= 1
    assert sp["landmarks"] < s["landmarks"]
    rec = pycolmap.Reconstruction(tmp_path / "sp50" / "colmap")
    assert rec.num_reg_images() == sp["registered"]
    assert min(p.track.length() for p in rec.points3D.values()) >= 2
    check_map(tmp_path / "sp50")  # a first-class map: same files, same checks
    lm = np.load(tmp_path / "sp50" / "landmarks.npz")
    assert len(lm["xyz"]) == sp["landmarks"] and lm["track_len"].min() >= 2
    assert len(np.load(tmp_path / "sp50" / "cameras.npz")["name"]) == sp["registered"]
    # seeded: the same level and seed removes the same cameras
    again = sparsify.main(out, 50, tmp_path / "again", seed=0)
    assert again == sp


def _table(d):
    t = pq.read_table(sorted((d / "viewpoints").glob("chunk-*.parquet")))
    return t.sort_by([("waypoint", "ascending"), ("sparsity", "ascending"), ("row", "ascending"), ("col", "ascending")])


def test_same_seed_same_labels_across_workers_and_resume(small_map, tmp_path):
    out, _ = small_map
    scene = out.parent / "scene.glb"
    a = labels.main(scene, out, tmp_path / "a", SMALL)
    # two workers from a fresh process (forked: it has no GL context yet) give the in-process labels
    run = (
        "import sys; from pathlib import Path; from pipeline.geometry import Grid; from pipeline.labelling.labels import LabelConfig, main; "
        "main(*map(Path, sys.argv[1:]), LabelConfig(waypoints=2, grid=Grid(3, 6), workers=2, chunk=1))"
    )
    subprocess.run([sys.executable, "-c", run, str(scene), str(out), str(tmp_path / "b")], check=True, cwd=ROOT)
    b = json.loads((tmp_path / "b" / "summary.json").read_text())
    ta, tb = _table(tmp_path / "a"), _table(tmp_path / "b")
    assert ta.num_rows == 2 * 18 and ta.schema == SCHEMA
    assert ta.column("status").to_pylist() == tb.column("status").to_pylist()
    np.testing.assert_allclose(ta.column("t_err_m").to_numpy(), tb.column("t_err_m").to_numpy(), equal_nan=True)
    assert a["success_rate"] == b["success_rate"]
    # failures are rows with NaN errors, never dropped
    st = np.array(ta.column("status").to_pylist())
    assert np.all(np.isnan(ta.column("t_err_m").to_numpy()[st != STATUS_OK]))
    # resume: a lost chunk is recomputed, the finished one is kept as it was
    kept = tmp_path / "b" / "viewpoints" / "chunk-00000.parquet"
    mtime = kept.stat().st_mtime_ns
    (tmp_path / "b" / "viewpoints" / "chunk-00001.parquet").unlink()
    c = labels.main(scene, out, tmp_path / "b", SMALL)
    assert kept.stat().st_mtime_ns == mtime and c["success_rate"] == a["success_rate"]
    # other inputs in the same folder: the old chunks are discarded, not mixed in
    finer = labels.main(scene, out, tmp_path / "b", LabelConfig(**{**SMALL.__dict__, "grid": Grid(3, 9)}))
    assert finer["viewpoints"] == 2 * 27 and _table(tmp_path / "b").num_rows == 2 * 27
    other = labels.main(scene, out, tmp_path / "c", LabelConfig(**{**SMALL.__dict__, "seed": 1}))
    assert pq.read_table(tmp_path / "c" / "waypoints.parquet")["x"] != pq.read_table(tmp_path / "a" / "waypoints.parquet")["x"]
    assert other["waypoints"] == 2


def test_summary_on_known_errors(tmp_path):
    (tmp_path / "viewpoints").mkdir()
    # waypoint 0: one success, one failure (mixed); waypoint 1: both fail
    rows = {
        "waypoint": [0, 0, 1, 1], "row": [0, 0, 0, 0], "col": [0, 1, 0, 1], "yaw_deg": [0.0] * 4, "pitch_deg": [0.0] * 4, "roll_deg": [0.0] * 4,
        "sparsity": [0] * 4, "status": ["ok", "ok", "pnp_failed", "ok"], "n_features": [1] * 4, "n_matches": [1] * 4, "n_inliers": [1] * 4,
        "t_err_m": [0.01, 0.3, np.nan, 1.0], "r_err_deg": [0.1, 1.0, np.nan, 20.0],
    }  # fmt: skip
    pq.write_table(pa.table(rows, schema=SCHEMA), tmp_path / "viewpoints" / "chunk-00000.parquet")
    s = summarize(tmp_path, 2, (0,))[0]
    assert s["success_rate"]["0.25m/2deg"] == 0.25 and s["success_rate"]["0.5m/5deg"] == 0.5
    assert s["upper_bound"]["0.25m/2deg"] == 0.5 and s["mixed_waypoints_fraction"]["0.25m/2deg"] == 0.5
    assert s["success_rate"]["0.05m/0.4deg"] == 0.25 and s["status"] == {"ok": 3, "pnp_failed": 1}
    assert s["per_waypoint_success"]["0.25m/2deg"] == [0.5, 0.0]
    assert not success(np.array([np.nan]), np.array([np.nan]), 5, 10)[0]


def test_failed_map_is_a_clear_error(tmp_path, small_map):
    bad = tmp_path / "badmap"
    bad.mkdir()
    with pytest.raises(InputError, match="not a map folder"):
        check_map(bad)
    (bad / "landmarks.npz").write_bytes(b"")
    (bad / "summary.json").write_text(json.dumps({"passed": False, "reason": "only 10/100 mapping images registered"}))
    with pytest.raises(InputError, match="quality gate") as e:
        labels.main(small_map[0].parent / "scene.glb", bad, tmp_path / "out", SMALL)
    assert "10/100" in str(e.value) and "badmap" in str(e.value)


def test_cli_label_and_sparsify_json(small_map, tmp_path):
    out, _ = small_map
    scene = out.parent / "scene.glb"
    r = actloc("label", "--scene", scene, "--map", out, "--waypoints", 1, "--grid", 3, 6, "--workers", 1, "--out", tmp_path / "l", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    d = json.loads(r.stdout.strip().splitlines()[-1])
    for key in ("waypoints", "viewpoints", "success_rate", "upper_bound", "mixed_waypoints_fraction", "seconds_per_waypoint"):
        assert key in d
    assert d["waypoints"] == 1 and d["viewpoints"] == 18 and "0.25m/2deg" in d["success_rate"] and "0.25m/2deg" in d["upper_bound"]
    r = actloc("map", "sparsify", "--map", out, "--level", 30, "--out", tmp_path / "s30", "--json")
    assert r.returncode == 0, r.stderr[-2000:]
    assert json.loads(r.stdout)["sparsity"] == 30
    r = actloc("map", "sparsify", "--map", out, "--out", tmp_path / "all", "--json")  # the default levels 10..90
    levels = json.loads(r.stdout)["levels"]
    assert r.returncode == 0 and list(levels) == [str(k) for k in range(10, 100, 10)]
    kept = [v["registered"] for v in levels.values()]
    assert kept == sorted(kept, reverse=True) and (tmp_path / "all" / "sparsity-90" / "landmarks.npz").exists()
    r = actloc("map", "sparsify", "--map", out, "--level", 100, "--out", tmp_path / "s100")
    assert r.returncode == 2 and "--level" in r.stderr


def test_the_pool_forks_only_a_process_without_a_gl_context():
    """A fork of a process that made a GL context would inherit the driver's state: such a process spawns instead."""
    code = (
        "from pipeline.labelling import labels; from pipeline.rendering import render; a = labels._pool_context().get_start_method(); "
        "render.create_context().release(); print(a, labels._pool_context().get_start_method())"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    assert r.stdout.split()[-2:] == ["fork", "spawn"]


def test_a_rebuilt_identical_map_keeps_its_labels_and_a_changed_one_does_not(small_map, tmp_path):
    """A map rebuilt after a cache miss differs from the first only in how long it took: its labels must survive a
    resume; a map whose content changed must not keep them."""
    import shutil

    src, _ = small_map
    m = tmp_path / "map"
    shutil.copytree(src, m, ignore=shutil.ignore_patterns("sfm_work"))
    scene, out, cfg = src.parent / "scene.glb", tmp_path / "labels", LabelConfig(**{**SMALL.__dict__, "waypoints": 1})
    labels.main(scene, m, out, cfg)
    chunk = out / "viewpoints" / "chunk-00000.parquet"
    first = chunk.stat().st_mtime_ns
    summary = json.loads((m / "summary.json").read_text())
    (m / "summary.json").write_text(json.dumps(summary | {"seconds": summary["seconds"] + 100.0, "stage_seconds": {}}))
    labels.main(scene, m, out, cfg)
    assert chunk.stat().st_mtime_ns == first
    (m / "summary.json").write_text(json.dumps(summary | {"mean_reproj_error_px": 0.01}))
    labels.main(scene, m, out, cfg)
    assert chunk.stat().st_mtime_ns != first


FAULTS = """
import resource, sys
import numpy as np
from pipeline.malloc import keep_freed_memory
if sys.argv[1] == "worker":  # a label worker's set-up (renderer, SIFT, map index) must keep it on its own
    from pipeline.labelling import labels
    labels._init_worker(sys.argv[2], {0: sys.argv[3]}, labels.LabelConfig())
kept = keep_freed_memory() if sys.argv[1] == "keep" else sys.argv[1]
def scale_space():  # what SIFT allocates per 2x-upsampled 320x320 view: a dozen 640x640 float images, freed after
    levels = [np.ones((640, 640), np.float32) for _ in range(12)]
    return sum(float(x[0, 0]) for x in levels)
scale_space()
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    scale_space()
print(kept, (resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before) / 10)
"""


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's mallopt")
def test_kept_freed_memory_spares_sift_page_faults(small_map):
    """SIFT's scale space (~20 MB a view) is freed and allocated again for every view; with glibc's default trim
    threshold the freed heap top goes back to the kernel and the next view faults every page in (in label workers a
    quarter of SIFT's time here). Kept, a later view reuses the pages; a label worker keeps it from its set-up on."""
    out, _ = small_map

    def faults(*args: str) -> tuple[str, float]:
        r = subprocess.run([sys.executable, "-c", FAULTS, *args], capture_output=True, text=True, cwd=ROOT, check=True)
        mode, per_view = r.stdout.split("\n")[-2].split()
        return mode, float(per_view)

    default, kept, worker = faults("default"), faults("keep"), faults("worker", str(out.parent / "scene.glb"), str(out))
    assert kept[0] == "True"
    assert default[1] > 1000  # pages per view by default (a 640x640 float image is 400 pages)
    assert kept[1] < default[1] / 10
    assert worker[1] < default[1] / 10


def test_views_described_before_the_map_give_the_same_labels_and_are_not_trusted_for_other_inputs(small_map, tmp_path):
    """A build renders and describes a chunk's views beside the map (describe_chunk) and labels them after: the same
    rows as labelling in one go. A described file made with other SIFT options is not used, and labelling removes it."""
    out, _ = small_map
    scene, cfg = out.parent / "scene.glb", SMALL
    K, _ = load_capture(out / "capture")
    fcfg = features.load(out)
    inline = tmp_path / "inline"
    labels.main(scene, out, inline, cfg)
    split = tmp_path / "split"
    chunks = labels.plan_waypoints(scene, split, cfg)
    assert chunks == [0, 1] and not (split / "viewpoints").exists()  # no map needed so far
    for c in chunks:
        t = labels.describe_chunk(scene, split, c, cfg, fcfg, K)
        assert t["extract"] > 0 and (split / "features" / f"chunk-{c:05d}.npz").is_file()
    # chunk 1 described with other SIFT options: not trusted, described again as the map's
    other = features.FeatureConfig(fcfg.extractor, fcfg.max_features, 2 * fcfg.peak_threshold)
    (split / "features" / "chunk-00001.npz").unlink()
    labels.describe_chunk(scene, split, 1, cfg, other, K)
    map_dirs = labels.sparsify_levels(scene, out, split, cfg)
    for c in chunks:
        labels.label_chunk(scene, map_dirs, split, c, cfg)
    assert not list((split / "features").iterdir())
    a, b = _table(inline), _table(split)
    assert a.num_rows == b.num_rows == 2 * 18
    for col in ("status", "n_features", "n_matches", "n_inliers"):
        assert a.column(col).to_pylist() == b.column(col).to_pylist(), col
    for col in ("t_err_m", "r_err_deg"):
        np.testing.assert_array_equal(a.column(col).to_numpy(), b.column(col).to_numpy())
    labels.release_worker()


def test_a_label_worker_keeps_its_renderer_for_the_next_chunk_and_not_across_a_rebuilt_map(small_map, tmp_path):
    import os
    import shutil

    src, _ = small_map
    m = tmp_path / "map"
    shutil.copytree(src, m, ignore=shutil.ignore_patterns("sfm_work"))
    scene, out, cfg = src.parent / "scene.glb", tmp_path / "labels", SMALL
    map_dirs = labels.sample_and_sparsify(scene, m, out, cfg)
    labels.label_chunk(scene, map_dirs, out, 0, cfg)
    renderer, index = labels._W["renderer"], labels._W["index"][0]
    labels.label_chunk(scene, map_dirs, out, 1, cfg)
    assert labels._W["renderer"] is renderer and labels._W["index"][0] is index
    st = (m / "landmarks.npz").stat()  # the map rebuilt in place: the same folder, another file
    os.utime(m / "landmarks.npz", ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    (out / "viewpoints" / "chunk-00001.parquet").unlink()
    labels.label_chunk(scene, map_dirs, out, 1, cfg)
    assert labels._W["renderer"] is renderer and labels._W["index"][0] is not index
    labels.release_worker()
    assert "renderer" not in labels._W
