"""Flow `evaluate`: ActLoc vs the baselines on a dataset version, a report folder and Prefect artifacts.
Deployed as `evaluate/nightly` on a cron schedule (prefect.yaml); "latest" resolves the newest model/version."""

from __future__ import annotations

from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from flows import presets
from model import registry as model_registry
from storage import versions


@task(name="evaluate-and-report")
def evaluate_task(root: str, version: str, checkpoints: list[str], cfg, reports: str) -> tuple[dict, str, dict | None]:
    """Every method, the report folder and the planning table (when the split has paths): model.reports.report's one way.
    The results as their results.json holds them (plain JSON for Prefect), with the planning summary."""
    import json

    from model.reports.report import evaluate_and_write

    res, out = evaluate_and_write(Path(root), version, [Path(c) for c in checkpoints], cfg, Path(reports))
    plain = json.loads((out / "results.json").read_text())
    if "planning" in res:
        plain["planning"] = res["planning"]
    return plain, str(out), res.get("planning_results")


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
    from model.evaluation.evaluate import EvalConfig
    from model.reports.report import markdown

    p = presets.get(preset)
    root, registry, reports = root or p.root, registry or p.registry, reports or p.reports
    levels, lwl_epochs = levels or p.eval_levels, lwl_epochs or p.lwl_epochs
    log = get_run_logger()
    ckpts, name = model_registry.resolve(Path(registry), model), versions.resolve(Path(root), version)
    kw = {"thresholds": tuple(tuple(t) for t in thresholds)} if thresholds else {}
    cfg = EvalConfig(split=split, levels=tuple(levels), lwl_epochs=lwl_epochs, **kw)
    log.info("evaluating %s on %s/%s", ", ".join(map(str, ckpts)), name, split)
    res, out, plan = evaluate_task(root, name, [str(c) for c in ckpts], cfg, reports)
    create_markdown_artifact(markdown(res), key="evaluation-report", description=f"evaluation of {name}")
    create_table_artifact(
        [{"method": m, **{k: round(100 * v, 2) for k, v in s.items()}, "ms_per_waypoint": res["ms_per_waypoint"].get(m)} for m, s in res["methods"].items()],
        key="evaluation-success",
    )
    if plan is not None:
        from model.reports.plan_report import markdown as plan_markdown

        create_markdown_artifact(plan_markdown(plan), key="planning-report", description=f"planning evaluation of {name}")
    for r in res["regressions"]:
        log.warning("regression: %s", r)
    log.info("report in %s", out)
    return res
