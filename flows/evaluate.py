"""Flow `evaluate`: ActLoc vs the baselines on a dataset version, a report folder and Prefect artifacts.
Deployed as `evaluate/nightly` on a cron schedule (prefect.yaml); "latest" resolves the newest model/version."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from pipeline.errors import InputError


def latest_checkpoint(registry: Path) -> Path:
    found = sorted(Path(registry).glob("*/best.pt"), key=lambda p: p.stat().st_mtime)
    if not found:
        raise InputError(registry, "holds no trained model (no */best.pt)", "Train one first: actloc train (or the train/default deployment).")
    return found[-1]


def latest_version(root: Path) -> str:
    from storage.versions import list_versions, load_version

    names = list_versions(root)
    if not names:
        raise InputError(root, "has no published versions", "Build one first: actloc build (or build-dataset/default).")
    return max(names, key=lambda n: load_version(root, n)["created"])


def resolve(root: str, registry: str, model: str, version: str) -> tuple[list[Path], str]:
    ckpts = [latest_checkpoint(Path(registry))] if model == "latest" else [Path(m) for m in model.split(",") if m]
    for c in ckpts:
        if not c.is_file():
            raise InputError(c, "is not a checkpoint file", "Pass best.pt of a run under the model registry, or 'latest'.")
    return ckpts, latest_version(Path(root)) if version == "latest" else version


@task(name="evaluate-methods")
def evaluate_task(root: str, version: str, checkpoints: list[str], cfg) -> dict:
    from model.evaluate import evaluate

    return evaluate(Path(root), version, [Path(c) for c in checkpoints], cfg)


@task(name="write-report")
def report_task(results: dict, reports: str, tolerance: float) -> str:
    from model.report import write

    return str(write(results, Path(reports), tolerance))


@flow(name="evaluate", log_prints=True)
def evaluate_model(
    root: str = "data/dataset",
    version: str = "latest",
    model: str = "latest",
    registry: str = "models",
    reports: str = "reports",
    split: str = "test",
    levels: tuple[int, ...] = (0, 50),
    thresholds: list[tuple[float, float]] | None = None,
    lwl_epochs: int = 30,
) -> dict:
    """Evaluate `model` (a checkpoint, several comma-separated for ablations, or "latest") on `version` ("latest")."""
    from model.evaluate import EvalConfig
    from model.report import markdown

    log = get_run_logger()
    ckpts, name = resolve(root, registry, model, version)
    kw = {"thresholds": tuple(tuple(t) for t in thresholds)} if thresholds else {}
    cfg = EvalConfig(split=split, levels=tuple(levels), lwl_epochs=lwl_epochs, **kw)
    log.info("evaluating %s on %s/%s", ", ".join(map(str, ckpts)), name, split)
    res = evaluate_task(root, name, [str(c) for c in ckpts], cfg)
    out = report_task(res, reports, cfg.regression_tolerance)
    import json

    res = json.loads((Path(out) / "results.json").read_text())
    create_markdown_artifact(markdown(res), key="evaluation-report", description=f"evaluation of {name}")
    create_table_artifact(
        [{"method": m, **{k: round(100 * v, 2) for k, v in s.items()}, "ms_per_waypoint": res["ms_per_waypoint"].get(m)} for m, s in res["methods"].items()],
        key="evaluation-success",
    )
    for r in res["regressions"]:
        log.warning("regression: %s", r)
    log.info("report in %s", out)
    return res
