"""The benchmark (docs/benchmark.md) as a Prefect flow: every step of the chain a task, in order, each skipped when
what it makes is there, so a stopped benchmark resumes where it stopped (`actloc benchmark`, `make benchmark`).

The chain: the sealed test split's homes and versions (built before anything is tuned beside them), the catalog
generator's training homes and their version, Sweet Home 3D's non-reserved example homes as the stress track, the
recipe chosen on val, one scoring of the chosen run and the paper-faithful ablation on each sealed track (skipped
when that track's committed results.json already holds a scoring of the same checkpoints: the sealed split is scored
once per method, docs/protocol.md), the tracks side by side, and the chosen run released as the pretrained model.

A step runs an `actloc` command in a child process (its own log lines under the task's), as the Makefile did; what
a step reads from an earlier one (the chosen run) is read when it starts. ``steps(cfg)`` is the chain as data.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from prefect import flow, get_run_logger, task

from pipeline.errors import InputError, StageFailed


def actloc(*args: str) -> list[str]:
    return [sys.executable, "-m", "actloc", *args, "--json"]


@dataclass(frozen=True)
class Track:
    name: str  # its folder under <out>/sealed/ and its column in tracks.md
    preset: str
    version: str
    root: str


@dataclass(frozen=True)
class BenchmarkConfig:
    """Every default the Makefile's benchmark used; a field given explicitly wins."""

    out: str = "benchmarks/results"
    reports: str = "reports"
    models: str = "models"  # the registry folder; the candidates train into <models>/<train_version>/
    catalog_root: str = "data/catalog"
    train_homes: str = "data/sources/catalog14"
    train_version: str = "catalog14"
    train_seeds: tuple[int, ...] = tuple(range(101, 115))
    heldout_homes: str = "data/sources/catalog-heldout"
    heldout_seeds: tuple[int, ...] = (110, 111, 301, 302, 303, 304, 305, 306)
    procedural_seeds: tuple[int, ...] = (1004, 1006, 1007, 1008, 1009, 1010, 1011, 1012, 1018, 1019, 2000, 2001, 2002, 2003, 2004, 2005)
    real_homes: str = "data/sources/sweethome"
    recipes: str = "1,6,16,18,19,20"
    ablation: str = "recipe-1"  # the paper-faithful run scored beside the chosen one
    epochs: int = 8
    levels: str = "0,30,60,90"
    tracks: tuple[Track, ...] = (
        Track("procedural", "benchmark", "heldout", "data/benchmark"),
        Track("catalog", "catalog-heldout", "catalog-heldout", "data/catalog"),
        Track("real-stress", "realhomes", "realhomes", "data/realhomes"),
    )

    @property
    def registry(self) -> Path:
        return Path(self.models) / self.train_version

    @property
    def recipe(self) -> Path:
        return Path(self.out) / self.train_version / "recipe.json"

    def chosen_run(self) -> Path:
        """The run the recipe step chose (read when a later step starts)."""
        return self.registry / json.loads(self.recipe.read_text())["name"]


@dataclass(frozen=True)
class Step:
    name: str
    argv: Callable[[], list[str]]  # the command, built when the step starts (it may read an earlier step's product)
    done: Callable[[], bool] = lambda: False  # what says the step's product is there
    env: dict = field(default_factory=dict)
    after: Callable[[dict], None] | None = None  # what the step does with the command's --json summary
    repeat: bool = False  # run the command again until done (one home per run)


def _version_exists(root: str, version: str) -> Callable[[], bool]:
    return lambda: (Path(root) / "versions" / f"{version}.json").is_file()


def _homes(folder: str, seeds: tuple[int, ...]) -> Step:
    """The catalog generator's homes of ``seeds`` as .sh3d files (one command per missing home, in one step)."""
    paths = [Path(folder) / f"catalog{s}.sh3d" for s in seeds]
    missing = lambda: [(s, p) for s, p in zip(seeds, paths, strict=True) if not p.is_file()]  # noqa: E731

    def argv() -> list[str]:
        s, p = missing()[0]
        return actloc("scene", "generate", "--generator", "catalog", "--seed", str(s), "--rooms", str(4 + s % 4), "--out", str(p))

    return Step(f"homes-{Path(folder).name}", argv, done=lambda: not missing(), repeat=True)


def _scored(cfg: BenchmarkConfig, t: Track) -> Callable[[], bool]:
    """The track's committed results hold a scoring of exactly these checkpoints (by sha256): never score it again."""

    def done() -> bool:
        from storage.layout import sha256_file

        res = Path(cfg.out) / "sealed" / t.name / "results.json"
        if not res.is_file() or not cfg.recipe.is_file():
            return False
        had = set(json.loads(res.read_text()).get("provenance", {}).get("checkpoints", {}).values())
        now = {sha256_file(r / "best.pt") for r in (cfg.chosen_run(), cfg.registry / cfg.ablation) if (r / "best.pt").is_file()}
        return bool(now) and now == had

    return done


def _keep_report(cfg: BenchmarkConfig, t: Track) -> Callable[[dict], None]:
    """Copy the scoring's report, results.json and charts under <out>/sealed/<track>/ (the committed record)."""

    def keep(summary: dict) -> None:
        src, dst = Path(summary["report"]).parent, Path(cfg.out) / "sealed" / t.name
        dst.mkdir(parents=True, exist_ok=True)
        for old in dst.glob("*.png"):
            old.unlink()
        for f in [src / "report.md", src / "results.json", *src.glob("*.png")]:
            shutil.copy2(f, dst / f.name)

    return keep


def _released(cfg: BenchmarkConfig) -> Callable[[], bool]:
    """The pretrained model is the chosen run's best.pt, with its fitted baselines beside it."""

    def done() -> bool:
        from model.registry import PRETRAINED
        from storage.layout import sha256_file

        if not cfg.recipe.is_file() or not PRETRAINED.is_file() or not (PRETRAINED.parent / "baselines.pt").is_file():
            return False
        chosen = cfg.chosen_run() / "best.pt"
        return chosen.is_file() and sha256_file(chosen) == sha256_file(PRETRAINED)

    return done


def steps(cfg: BenchmarkConfig) -> list[Step]:
    """The chain, in order."""
    one_thread, two = {"OMP_NUM_THREADS": "1"}, {"OMP_NUM_THREADS": "2"}
    seeds = ",".join(map(str, cfg.procedural_seeds))
    chain = [
        _homes(cfg.heldout_homes, cfg.heldout_seeds),
        Step("build-heldout", lambda: actloc("build", "--preset", "benchmark", "--version", "heldout", "--seeds", seeds),
             _version_exists("data/benchmark", "heldout")),
        Step("build-catalog-heldout", lambda: actloc("build", "--preset", "catalog-heldout", "--meshes", cfg.heldout_homes, "--version", "catalog-heldout"),
             _version_exists(cfg.catalog_root, "catalog-heldout")),
        _homes(cfg.train_homes, cfg.train_seeds),
        Step("build-train", lambda: actloc("build", "--preset", "catalog", "--meshes", cfg.train_homes, "--version", cfg.train_version),
             _version_exists(cfg.catalog_root, cfg.train_version)),
        Step("real-homes", lambda: actloc("scene", "sweethome", "--out", cfg.real_homes), lambda: any(Path(cfg.real_homes).glob("*.sh3d"))),
        Step("build-real-homes", lambda: actloc("build", "--preset", "realhomes", "--meshes", cfg.real_homes, "--version", "realhomes"),
             _version_exists("data/realhomes", "realhomes")),
        Step("recipe", lambda: actloc("protocol", "recipe", "--root", cfg.catalog_root, "--version", cfg.train_version, "--recipes", cfg.recipes,
                                      "--epochs", str(cfg.epochs), "--registry", str(cfg.registry), "--out", str(cfg.recipe.parent),
                                      "--val-track", "procedural=data/benchmark:heldout", "--own-val-track", "catalog"),
             lambda: cfg.recipe.is_file(), env=two),
    ]  # fmt: skip
    for t in cfg.tracks:
        chain.append(Step(
            f"score-{t.name}",
            lambda t=t: actloc("evaluate", "--preset", t.preset, "--version", t.version, "--root", t.root,
                               "--model", f"{cfg.chosen_run() / 'best.pt'},{cfg.registry / cfg.ablation / 'best.pt'}",
                               "--fit-root", cfg.catalog_root, "--fit-version", cfg.train_version, "--levels", cfg.levels, "--out", cfg.reports,
                               "--log", str(Path(cfg.out) / "test_log.tsv"), "--recipe", str(cfg.recipe)),
            _scored(cfg, t), env=one_thread, after=_keep_report(cfg, t),
        ))  # fmt: skip
    sealed = [f"{t.name}={Path(cfg.out) / 'sealed' / t.name / 'results.json'}" for t in cfg.tracks]
    chain.append(Step("tracks", lambda: [sys.executable, "-m", "model.reports.tracks", *sealed, "--out", str(Path(cfg.out) / "tracks.md")]))
    chain.append(Step("release", lambda: actloc("protocol", "release", "--run", str(cfg.chosen_run()), "--recipe", str(cfg.recipe)), _released(cfg)))
    return chain


@task(name="benchmark-step", task_run_name="{name}")
def run_step(cfg: BenchmarkConfig, name: str) -> dict:
    """One step's command (again until its product is there, for a step of several homes); its --json summary."""
    log = get_run_logger()
    step = {s.name: s for s in steps(cfg)}[name]
    while True:
        argv = step.argv()
        log.info("%s: %s", name, " ".join(argv[2:]))
        r = subprocess.run(argv, env=os.environ | step.env, capture_output=True, text=True)
        for line in r.stderr.strip().splitlines()[-20:]:
            log.info("  %s", line)
        if r.returncode:
            last = r.stderr.strip().splitlines()[-1] if r.stderr.strip() else ""
            raise StageFailed(name, f"{' '.join(argv[2:4])} exited {r.returncode}: {last}")
        lines = [ln for ln in r.stdout.splitlines() if ln.startswith("{")]
        summary = json.loads(lines[-1]) if lines else {}
        if step.after:
            step.after(summary)
        if not step.repeat or step.done():
            return summary


@flow(name="benchmark", log_prints=True)
def benchmark(cfg: BenchmarkConfig = BenchmarkConfig(), only: tuple[str, ...] = ()) -> dict[str, str]:
    """Every step not yet done, in order (``only``: these steps alone, still in order); returns step -> ran|skipped."""
    log = get_run_logger()
    chain = steps(cfg)
    unknown = set(only) - {s.name for s in chain}
    if unknown:
        raise InputError("--only", f"names no step: {sorted(unknown)}", f"Use step names: {', '.join(s.name for s in chain)}.")
    out = {}
    for step in chain:
        if only and step.name not in only:
            continue
        if step.done():
            log.info("%s: done already, skipped", step.name)
            out[step.name] = "skipped"
            continue
        run_step(cfg, step.name)
        out[step.name] = "ran"
    return out
