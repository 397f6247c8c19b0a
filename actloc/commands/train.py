"""`actloc train`: train ActLoc on a dataset version into the model registry (defaults: the preset's, then TrainConfig's)."""

from __future__ import annotations

import sys
from pathlib import Path

from actloc.common import add_common, bar, count, emit, nonnegative, percent_list, positive, positive_int
from flows.presets import DEFAULT, PRESETS, get

SETTINGS = (
    "split",
    "val_split",
    "threshold",
    "levels",
    "size",
    "variant",
    "classes",
    "epochs",
    "batch_size",
    "lr",
    "seed",
    "device",
    "workers",
    "name",
    "rotate",
    "density",
    "visibility",
    "selection_loss",
    "reliability",
    "redraw",
    "readout",
    "tracks",
    "matchable",
    "observation_bias",
)


def run(args) -> int:
    from model import train

    p = get(args.preset)
    recipe, run_name = train.read_recipe(args.recipe) if args.recipe else ({}, None)
    params = dict(p.train) | recipe | ({"name": run_name} if run_name else {})
    params |= {"root": args.root or p.root, "version": args.version or p.version, "registry": args.registry or p.registry}
    params |= {k: getattr(args, k) for k in SETTINGS if getattr(args, k) is not None}
    for cap in ("max_landmarks", "max_cameras"):
        if getattr(args, cap) is not None:
            params[cap] = getattr(args, cap) or None  # 0: no cap
    cfg = train.train_config(**params)

    def on_epoch(r):
        print(
            f"epoch {r['epoch'] + 1}: loss {r['train_loss']:.4f}/{r['val_loss']:.4f} (train/val), val acc {r['val_accuracy']:.3f}, "
            f"val selection {r['val_selection_success']:.3f} (random {r['val_random']:.3f}, upper bound {r['val_upper_bound']:.3f})",
            file=sys.stderr,
        )

    meta = train.main(cfg, resume=args.resume, progress=lambda loader, epoch: bar(f"epoch {epoch + 1}/{cfg.epochs}", "batch")(loader), on_epoch=on_epoch)
    d = {k: meta[k] for k in ("checkpoint", "best_epoch", "best_val_selection_success", "parameters", "dataset_version", "epochs_done", "device")}
    d["last"] = meta["metrics"][-1] if meta["metrics"] else {}
    emit(args, d, f"best checkpoint {d['checkpoint']} (epoch {d['best_epoch']}): val selection success {d['best_val_selection_success']:.1%}")
    return 0


def register(sub) -> None:
    d = DEFAULT
    tr = sub.add_parser("train", help="train ActLoc on a dataset version into the model registry (defaults: the preset's)")
    tr.add_argument("--preset", default=d.name, help=f"named defaults: {', '.join(PRESETS)} (default {d.name}: {d.train})")
    tr.add_argument("--root", help=f"dataset root (default {d.root})")
    tr.add_argument("--recipe", type=Path, help="a recipe file (JSON, its 'train' settings over the preset's; flags win): the protocol's choice")
    tr.add_argument("--version", help=f"dataset version (default: the preset's name, {d.version})")
    tr.add_argument("--split")
    tr.add_argument("--val-split")
    tr.add_argument("--threshold", type=positive, nargs=2, metavar=("M", "DEG"), help="label threshold (default 0.25 2)")
    tr.add_argument("--levels", type=percent_list, help="sparsity levels to sample from, e.g. 0,50")
    tr.add_argument("--size", choices=["tiny", "small", "medium", "full"], help="model size (full = the released architecture)")
    tr.add_argument("--variant", choices=["full", "cameras", "landmarks"])
    tr.add_argument("--classes", type=int, choices=[2, 4], help="2: good/bad; 4: error levels")
    tr.add_argument("--max-landmarks", type=count, help="landmark cap per sample (0: none)")
    tr.add_argument("--max-cameras", type=count, help="map cameras per sample, the nearest to the waypoint (0: all)")
    tr.add_argument("--rotate", action="store_const", const=True, help="exact augmentation: turn each sample's map by k yaw columns")
    tr.add_argument("--density", action="store_const", const=True, help="landmarks carry how many the cap merged into each (a 7th feature)")
    tr.add_argument("--visibility", action="store_const", const=True, help="the landmark count in each cell's view as a per-cell input")
    tr.add_argument("--reliability", action="store_const", const=True, help="landmarks carry their reprojection error and track length")
    tr.add_argument("--redraw", action="store_const", const=True, help="a new landmark subsample per sample each epoch")
    tr.add_argument("--readout", choices=["mean", "cells"], help="mean: the released pooled head; cells: a query per cell by its direction")
    tr.add_argument("--tracks", action="store_const", const=True, help="landmarks carry what the map's tracks say (from where each was seen, hidden or not)")
    tr.add_argument("--matchable", action="store_const", const=True, help="the `matchable` counts of each cell's view as per-cell inputs")
    tr.add_argument("--observation-bias", action="store_const", const=True,
                    help="the cell readout's attention biased by the cell's ray and the landmarks' track terms (needs --tracks, --readout cells)")  # fmt: skip
    tr.add_argument("--selection-loss", type=nonnegative, help="weight of a per-waypoint ranking loss over the cells (0: none)")
    tr.add_argument("--epochs", type=positive_int)
    tr.add_argument("--batch-size", type=positive_int)
    tr.add_argument("--lr", type=positive)
    tr.add_argument("--seed", type=count)
    tr.add_argument("--device", help="auto (CUDA if present, bf16 autocast there), cpu, cuda")
    tr.add_argument("--workers", type=count, help="DataLoader workers")
    tr.add_argument("--registry", help=f"model registry folder (default {d.registry})")
    tr.add_argument("--name", help="run folder under the registry")
    tr.add_argument("--resume", action="store_true", help="continue the run folder's last.pt")
    add_common(tr, scene=False)
    tr.set_defaults(fn=run)
