"""Flow `train`: train ActLoc on a dataset version into the model registry (thin: one task around model.train.main)."""

from __future__ import annotations

import base64
import json
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact

from flows import presets
from model.train import TrainConfig, train_config


@task(name="train-model")
def train_task(cfg: TrainConfig, resume: bool) -> dict:
    from model.train import main

    log = get_run_logger()

    def on_epoch(row: dict) -> None:
        log.info(
            "epoch %d: train loss %.4f, val loss %.4f, val acc %.3f, val selection %.3f (random %.3f, upper bound %.3f), %.1f samples/s",
            row["epoch"], row["train_loss"], row["val_loss"], row["val_accuracy"], row["val_selection_success"], row["val_random"],
            row["val_upper_bound"], row["samples_per_s"],
        )  # fmt: skip

    return main(cfg, resume=resume, on_epoch=on_epoch)


def train_markdown(meta: dict) -> str:
    m = meta["metrics"]
    best = m[meta["best_epoch"]] if m else {}
    lines = [
        f"# Training: {Path(meta['checkpoint']).parent.name}",
        "",
        f"Dataset version `{meta['dataset_version']}` · {meta['parameters']:,} parameters · device {meta['device']} · code {meta['code_version']}",
        "",
        f"Best epoch {meta.get('best_epoch')}: validation selection success **{100 * meta['best_val_selection_success']:.1f} %** "
        f"(random viewpoint {100 * best.get('val_random', float('nan')):.1f} %, upper bound {100 * best.get('val_upper_bound', float('nan')):.1f} %). "
        f"Checkpoint `{meta['checkpoint']}`; curves `{Path(meta['checkpoint']).with_name('curves.png')}`.",
        "",
        "| epoch | train loss | val loss | val acc | val selection | samples/s |",
        "|---|---|---|---|---|---|",
    ]
    lines += [
        f"| {r['epoch']} | {r['train_loss']:.4f} | {r['val_loss']:.4f} | {r['val_accuracy']:.3f} | {r['val_selection_success']:.3f} "
        f"| {r['samples_per_s']:.1f} |"
        for r in m
    ]
    curves = Path(meta["checkpoint"]).with_name("curves.png")
    if curves.exists():  # inline, so the artifact shows the curves without access to the run folder
        lines += ["", f"![training curves](data:image/png;base64,{base64.b64encode(curves.read_bytes()).decode()})"]
    return "\n".join(lines) + "\n"


@flow(name="train", log_prints=True)
def train_model(
    preset: str = "default",
    root: str | None = None,
    version: str | None = None,
    registry: str | None = None,
    name: str = "",
    settings: dict | None = None,
    resume: bool = False,
) -> dict:
    """Train and register a checkpoint; `resume` continues the run folder's last.pt. `settings` are model.train.TrainConfig
    fields (e.g. {"epochs": 40, "size": "full"}) over the preset's training settings (flows/presets.py)."""
    p = presets.get(preset)
    params = {"root": root or p.root, "version": version or p.version, "registry": registry or p.registry, "name": name}
    cfg = train_config(**(dict(p.train) | params | (settings or {})))
    meta = train_task(cfg, resume)
    create_markdown_artifact(train_markdown(meta), key="train-summary", description="ActLoc training")
    create_table_artifact([{k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()} for r in meta["metrics"]], key="train-metrics")
    get_run_logger().info("best checkpoint %s: %s", meta["checkpoint"], json.dumps({"val_selection_success": meta["best_val_selection_success"]}))
    return meta
