"""Flow `train`: train ActLoc on a dataset version into the model registry (thin: one task around model.train.main)."""

from __future__ import annotations

import base64
import json
from pathlib import Path

from prefect import flow, get_run_logger, task
from prefect.artifacts import create_markdown_artifact, create_table_artifact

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
    root: str = "data/dataset",
    version: str = "default",
    split: str = "train",
    val_split: str = "val",
    threshold: tuple[float, float] = (0.25, 2.0),
    levels: tuple[int, ...] = (0, 50),
    size: str = "small",
    variant: str = "full",
    classes: int = 2,
    max_landmarks: int | None = 128,
    epochs: int = 10,
    batch_size: int = 8,
    lr: float = 3e-4,
    seed: int = 0,
    device: str = "auto",
    registry: str = "models",
    name: str = "",
    resume: bool = False,
) -> dict:
    """Train and register a checkpoint; `resume` continues the run folder's last.pt."""
    params = {k: v for k, v in locals().items() if k != "resume"}
    cfg = train_config(**params)
    meta = train_task(cfg, resume)
    create_markdown_artifact(train_markdown(meta), key="train-summary", description="ActLoc training")
    create_table_artifact([{k: round(v, 4) if isinstance(v, float) else v for k, v in r.items()} for r in meta["metrics"]], key="train-metrics")
    get_run_logger().info("best checkpoint %s: %s", meta["checkpoint"], json.dumps({"val_selection_success": meta["best_val_selection_success"]}))
    return meta
