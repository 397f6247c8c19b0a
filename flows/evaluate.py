"""Flow `evaluate`: ActLoc vs the baselines on a dataset version, a report folder and Prefect artifacts.
Deployed as `evaluate/nightly` on a cron schedule (prefect.yaml); "latest" resolves the newest model/version."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from flows import presets
from model import registry as model_registry
from storage import versions


@task(name="evaluate-methods")
def evaluate_task(root: str, version: str, checkpoints: list[str], cfg) -> dict:
    from model.evaluate import evaluate

    return evaluate(Path(root), version, [Path(c) for c in checkpoints], cfg)


@task(name="write-report")
def report_task(results: dict, reports: str, tolerance: float) -> str:
    from model.report import write

    return str(write(results, Path(reports), tolerance))


@task(name="evaluate-planning")
def planning_task(root: str, version: str, checkpoint: str, levels: tuple[int, ...], lwl_epochs: int, out: str) -> dict | None:
    """The planning table, when the version's test scenes have paths (built with `paths`); None otherwise."""
    from model import plan_report

    return plan_report.beside_selection(Path(root), version, Path(checkpoint), Path(out), levels=levels, lwl_epochs=lwl_epochs)


@flow(name="evaluate", log_prints=True)
def evaluate_model(
    preset: str = "default",
    root: str | None = None,
    version: str = "latest",
    model: str = "latest",
    registry: str | None = None,
    reports: str | None = None,
    split: str = "test",
    levels: tuple[int, ...] | None = None,
    thresholds: list[tuple[float, float]] | None = None,
    lwl_epochs: int | None = None,
) -> dict:
    """Evaluate `model` (a checkpoint, several comma-separated for ablations, or "latest") on `version` ("latest");
    unset parameters come from the named preset (flows/presets.py)."""
    from model.evaluate import EvalConfig
    from model.report import markdown

    p = presets.get(preset)
    root, registry, reports = root or p.root, registry or p.registry, reports or p.reports
    levels, lwl_epochs = levels or p.eval_levels, lwl_epochs or p.lwl_epochs
    log = get_run_logger()
    ckpts, name = model_registry.resolve(Path(registry), model), versions.resolve(Path(root), version)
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
    plan = planning_task(root, name, str(ckpts[0]), tuple(levels), lwl_epochs, out)
    if plan is not None:
        from model.plan_report import SUMMARY_KEYS
        from model.plan_report import markdown as plan_markdown

        create_markdown_artifact(plan_markdown(plan), key="planning-report", description=f"planning evaluation of {name}")
        res["planning"] = {k: plan[k] for k in SUMMARY_KEYS}
    for r in res["regressions"]:
        log.warning("regression: %s", r)
    log.info("report in %s", out)
    return res
