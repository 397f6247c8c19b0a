"""Stage: train ActLoc on a dataset version (the authors never released their recipe; this one is ours).

Loss: cross-entropy with inverse-frequency class weights from the training split. Why weights and not
focal: the imbalance is moderate (about 2:1 good:bad on the default scenes, it flips on sparse maps)
and uniform within a class, so re-weighting the classes is enough; focal loss down-weights easy cells,
which here are the many all-fail up-looking cells the selection never picks anyway. AdamW with linear
warm-up and cosine decay. Validation on held-out scenes every epoch: loss, cell accuracy and the
selection metric (success of the argmax viewpoint at the training threshold). Checkpoints go to a
registry folder with metadata; the best by validation selection success is marked.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import DataLoader

from model.inputs import SampleConfig, VersionDataset, bias_columns, collate, landmark_features
from pipeline.atomic import write_json
from pipeline.contract import DEFAULT_LEVELS, HEADLINE_THRESHOLD, THRESHOLDS
from pipeline.errors import InputError
from pipeline.geometry import Intrinsics
from storage.layout import code_version
from storage.versions import Version, open_version

from . import registry
from .actloc import ActLoc, ActLocConfig, parameter_count

MODEL_SIZES = {  # model sizes; "full" is the released architecture
    "tiny": dict(dim=32, heads=4, ffn=64, self_layers=1, cross_layers=1, head_hidden=32, dropout=0.0),
    "small": dict(dim=64, heads=4, ffn=128, self_layers=2, cross_layers=2, head_hidden=128),
    "medium": dict(dim=128, heads=4, ffn=256, self_layers=3, cross_layers=2, head_hidden=256),
    "full": {},
}
LEVEL_THRESHOLDS = THRESHOLDS[1:4]  # 4-class labels: within the first, second, third, none


@dataclass(frozen=True)
class TrainConfig:
    root: str = "data/dataset"
    version: str = "default"
    split: str = "train"
    val_split: str = "val"
    threshold: tuple[float, float] = HEADLINE_THRESHOLD
    levels: tuple[int, ...] = DEFAULT_LEVELS  # sparsified maps as augmentation
    size: str = "small"
    variant: str = "full"
    classes: int = 2
    max_landmarks: int | None = 128  # the latency it costs per cap: python -m benchmarks.model (benchmarks/results/model_latency.txt)
    subsample: str = "voxel"  # how the cap picks landmarks: voxel | random
    max_cameras: int | None = None  # cap on map cameras (the nearest to the waypoint); None: all, as the released model
    rotate: bool = False  # exact augmentation: each training sample's map turned about the waypoint by k yaw columns (labels rolled by k)
    density: bool = False  # landmarks carry how many the cap merged into each (model.inputs.SampleConfig.density)
    visibility: bool = False  # the per-cell landmark count in view as an input (ActLocConfig.visibility)
    reliability: bool = False  # landmarks carry their reprojection error and track length (model.inputs.SampleConfig)
    redraw: bool = False  # a new landmark subsample per training sample each epoch (model.inputs.SampleConfig.redraw)
    readout: str = "mean"  # mean: the released pooled head; cells: per-cell direction queries (model.actloc.CellReadout)
    selection_loss: float = 0.0  # weight of selection_loss beside the per-cell cross-entropy (0: the paper's loss alone)
    tracks: bool = False  # landmarks carry their TRACK_FEATURES (model.inputs.SampleConfig.tracks)
    matchable: bool = False  # the per-cell `matchable` counts as inputs (model.inputs.WaypointTracks.grids)
    observation_bias: bool = False  # the cell readout's attention biased by the track terms (ActLocConfig.bias_columns)
    epochs: int = 10
    batch_size: int = 8
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup: float = 0.05  # fraction of steps
    seed: int = 0
    device: str = "auto"
    workers: int = 0
    registry: str = "models"
    name: str = ""  # run folder under the registry (default: version-size-variant-seed)
    model_overrides: dict = field(default_factory=dict)


def train_config(**params) -> TrainConfig:
    """Parameters (flow, CLI, a checkpoint's saved config) -> TrainConfig: lists become tuples, unknown names are an
    error. None is a value (max_landmarks=None: no cap); leave a name out to keep its default."""
    names = {f.name for f in fields(TrainConfig)}
    unknown = set(params) - names
    if unknown:
        raise TypeError(f"unknown training settings {sorted(unknown)}; use {sorted(names)}")
    for k in ("threshold", "levels"):
        if params.get(k) is not None:
            params[k] = tuple(params[k])
    return TrainConfig(**params)


RECIPE_FIELDS = ("levels", "size", "variant", "classes", "epochs", "batch_size", "lr", "max_landmarks", "max_cameras", "rotate", "density")
RECIPE_FIELDS += ("visibility", "selection_loss", "subsample", "threshold", "seed", "reliability", "redraw", "readout")
RECIPE_FIELDS += ("tracks", "matchable", "observation_bias")


def read_recipe(path: Path) -> tuple[dict, str | None]:
    """The training settings of a recipe file (benchmarks/results/recipe.json: the protocol's choice, made on val
    before the test split is scored), checked: only model and optimisation settings, never data or paths; and the
    run name it was chosen under (training it again with --resume reuses that run)."""
    try:
        doc = json.loads(Path(path).read_text())
        settings = dict(doc["train"])
    except FileNotFoundError:
        raise InputError(
            "--recipe", f"{path} does not exist", "Give a recipe file (benchmarks/results/recipe.json, written by actloc protocol recipe)."
        ) from None
    except (json.JSONDecodeError, KeyError, TypeError, ValueError):
        raise InputError("--recipe", f"{path} is not a recipe (JSON with a 'train' object)", "Rewrite it with actloc protocol recipe.") from None
    if bad := sorted(set(settings) - set(RECIPE_FIELDS)):
        raise InputError("--recipe", f"{path} sets {bad}, which a recipe may not", f"Use only {', '.join(RECIPE_FIELDS)}.")
    return settings, doc.get("name")


def sample_config(cfg: TrainConfig, **overrides) -> SampleConfig:
    """The reader settings a model was trained with (inference uses the same threshold, cap and subsampling)."""
    base = dict(threshold=tuple(cfg.threshold), levels=tuple(cfg.levels), max_landmarks=cfg.max_landmarks, subsample=cfg.subsample, seed=cfg.seed)
    base["max_cameras"] = cfg.max_cameras
    base["rotate"] = cfg.rotate
    base["density"] = cfg.density
    base["visibility"] = cfg.visibility
    base["reliability"] = cfg.reliability
    base["redraw"] = cfg.redraw
    base["tracks"] = cfg.tracks
    base["matchable"] = cfg.matchable
    return SampleConfig(**(base | overrides))


def resolve_device(device: str) -> torch.device:
    """auto: CUDA where there is one, else the CPU; a device asked for that this machine lacks is an input error."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError):
        raise InputError("--device", f"is {device!r}, not a torch device", "Use auto, cpu or cuda (cuda:N).") from None
    if dev.type == "cuda" and (not torch.cuda.is_available() or (dev.index or 0) >= torch.cuda.device_count()):
        raise InputError("--device", f"is {device!r}, but this machine has no such CUDA device", "Use --device cpu (or auto).")
    if dev.type not in ("cpu", "cuda"):
        raise InputError("--device", f"is {device!r}", "Use auto, cpu or cuda (cuda:N).")
    return dev


def model_config(cfg: TrainConfig, rows: int, cols: int, camera: Intrinsics | None = None) -> ActLocConfig:
    """``camera``: the label views' camera (VersionDataset.camera), which the visibility input needs at inference."""
    if cfg.size not in MODEL_SIZES:
        raise InputError("--size", f"is {cfg.size!r}", f"Use one of {sorted(MODEL_SIZES)}.")
    if cfg.observation_bias and not (cfg.tracks and cfg.readout == "cells"):
        raise InputError("--observation-bias", "biases the cell readout by the track features", "Pass --tracks and --readout cells with it.")
    sample = sample_config(cfg)
    n = landmark_features(sample)
    extra = ({"landmark_features": n} if n != 6 else {}) | ({"readout": cfg.readout} if cfg.readout != "mean" else {})
    if cfg.visibility or cfg.matchable:
        cam = camera or Intrinsics()
        extra |= {"visibility": cfg.visibility, "camera": (cam.width, cam.height, cam.fx, cam.fy, cam.cx, cam.cy)}
    if cfg.matchable:
        extra["matchable"] = 3
    if cfg.observation_bias:
        extra["bias_columns"] = bias_columns(sample)
    return ActLocConfig(rows=rows, cols=cols, classes=cfg.classes, variant=cfg.variant, **{**MODEL_SIZES[cfg.size], **extra, **cfg.model_overrides})


def targets(batch: dict, cfg: TrainConfig) -> torch.Tensor:
    """Per-cell class index: binary (1 = localizes within the threshold) or 4 error levels (0 = best, 3 = failed)."""
    if cfg.classes == 2:
        return batch["label"].long()
    t, r = batch["t_err"], batch["r_err"]
    level = torch.full(t.shape, len(LEVEL_THRESHOLDS), dtype=torch.long)
    for k in reversed(range(len(LEVEL_THRESHOLDS))):
        tm, rd = LEVEL_THRESHOLDS[k]
        level[(t <= tm) & (r <= rd)] = k  # NaN compares False: failures stay in the last class
    return level


def good_classes(cfg: TrainConfig) -> int:
    """Classes that count as 'localizes well' at the training threshold (multi-class: the levels within it)."""
    if cfg.classes == 2:
        return 1
    return 1 + max(k for k, th in enumerate(LEVEL_THRESHOLDS) if th[0] <= cfg.threshold[0] and th[1] <= cfg.threshold[1])


def class_weights(ds: VersionDataset, cfg: TrainConfig) -> torch.Tensor:
    counts = torch.zeros(cfg.classes)
    for i in range(len(ds)):
        s = ds[i]
        y = targets({k: s[k][None] for k in ("label", "t_err", "r_err")}, cfg)
        counts += torch.bincount(y.flatten(), minlength=cfg.classes).float()
    w = counts.sum() / (cfg.classes * counts.clamp(min=1))
    return (w / w.mean()).clamp(0.1, 10.0)


def p_good(logits: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    p = logits.float().softmax(dim=1)
    return p[:, 1] if cfg.classes == 2 else p[:, : good_classes(cfg)].sum(1)


def selection_loss(logits: torch.Tensor, label: torch.Tensor, cfg: TrainConfig) -> torch.Tensor:
    """Per waypoint, a softmax over its cells' log-odds toward the cells that localize (uniformly): the per-cell loss
    weighs every cell alike, while the evaluation scores only the argmax, i.e. how the cells rank within a waypoint.
    Waypoints where no cell localizes carry no ranking and are left out."""
    p = p_good(logits, cfg).clamp(1e-6, 1 - 1e-6).flatten(1)
    y = label.flatten(1).float()
    has = y.sum(1) > 0
    if not has.any():
        return logits.sum() * 0.0
    q = y[has] / y[has].sum(1, keepdim=True)
    return -(q * (p[has].log() - (-p[has]).log1p()).log_softmax(1)).sum(1).mean()


def argmax_success(prob: torch.Tensor, label: torch.Tensor) -> torch.Tensor:
    """Per waypoint: does the argmax-probability viewpoint localize? (B, H, W) -> (B,) bool."""
    idx = prob.flatten(1).argmax(dim=1)
    return label.flatten(1).gather(1, idx[:, None])[:, 0].bool()


def _batch_to(batch: dict, device: torch.device) -> dict:
    return {k: (v.to(device) if torch.is_tensor(v) else v) for k, v in batch.items()}


def validate(model: ActLoc, loader: DataLoader, cfg: TrainConfig, weights: torch.Tensor, device: torch.device) -> dict:
    model.eval()
    loss = acc = sel = ub = rnd = n = cells = 0.0
    with torch.no_grad():
        for batch in loader:
            b = _batch_to(batch, device)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
                logits = model(b)
            y = targets(batch, cfg).to(device)
            loss += float(torch.nn.functional.cross_entropy(logits.float(), y, weight=weights.to(device), reduction="sum"))
            acc += float((logits.argmax(1) == y).sum())
            lab = b["label"]
            sel += float(argmax_success(p_good(logits, cfg), lab).sum())
            ub += float(lab.flatten(1).any(1).sum())
            rnd += float(lab.float().flatten(1).mean(1).sum())
            n += len(lab)
            cells += y.numel()
    cells, n = max(cells, 1), max(n, 1)
    return {"loss": loss / cells, "accuracy": acc / cells, "selection_success": sel / n, "upper_bound": ub / n, "random": rnd / n}


def _lr_lambda(total: int, warmup: float):
    w = max(1, int(total * warmup))
    return lambda step: (step + 1) / w if step < w else 0.5 * (1 + math.cos(math.pi * (step - w) / max(1, total - w)))


def run_dir(cfg: TrainConfig) -> Path:
    return Path(cfg.registry) / (cfg.name or f"{cfg.version}-{cfg.size}-{cfg.variant}-c{cfg.classes}-s{cfg.seed}")


def _existing_run(out: Path, cfg: TrainConfig, resume: bool, device) -> dict | None:
    """The run folder's last checkpoint to resume from (None: a new run); a run is never overwritten, nor resumed
    with other settings."""
    if not (out / "last.pt").exists():
        return None
    ck = registry.read(out / "last.pt", device)
    # a setting added after the run was saved held its default then (a field is added with today's behaviour as default)
    # where the registry is named from (relative or absolute, or moved) does not change what the run trained
    now, then = ({k: v for k, v in config_dict(c).items() if k != "registry"} for c in (cfg, train_config(**ck["train_config"])))
    if then != now:
        changed = ", ".join(f"{k} {then.get(k)!r} -> {v!r}" for k, v in now.items() if then.get(k) != v)
        raise InputError(out, f"holds a run trained with other settings ({changed}); a run is never overwritten", "Pass --name NEW for a new run.")
    if not resume:
        raise InputError(out, "holds a run with these settings already; a run is never overwritten", "Pass --resume to continue (or reuse) it, or --name NEW.")
    return ck


def _restore(ck: dict, model, opt, sched, gen: torch.Generator, device: torch.device) -> tuple:
    """A run's state from its last checkpoint: (next epoch, best, history, best key, best epoch)."""
    model.load_state_dict(ck["model"])
    opt.load_state_dict(ck["optimizer"])
    sched.load_state_dict(ck["scheduler"])
    gen.set_state(ck["generator"].cpu())  # RNG states are CPU byte tensors; the checkpoint may load onto a GPU
    torch.set_rng_state(ck["torch_rng"].cpu())
    if device.type == "cuda" and ck.get("cuda_rng") is not None:
        torch.cuda.set_rng_state(ck["cuda_rng"].cpu(), device)
    best_key = tuple(ck["best_key"]) if ck.get("best_key") else None
    return ck["epoch"] + 1, ck["best"], ck["history"], best_key, ck["meta"].get("best_epoch")


def _run_meta(cfg: TrainConfig, v: Version, mcfg: ActLocConfig, model: ActLoc, weights: torch.Tensor, device: torch.device) -> dict:
    splits = v.splits
    return {
        "dataset_version": cfg.version,
        "train_scenes": list(splits.get(cfg.split, [])),  # evaluation refuses a test split that overlaps these
        "val_scenes": list(splits.get(cfg.val_split, [])),
        "root": str(Path(cfg.root).resolve()),
        "train_config": config_dict(cfg),
        "model_config": asdict(mcfg),
        "code_version": code_version(),
        "parameters": parameter_count(model),
        "class_weights": weights.tolist(),
        "device": str(device),
    }


def train_epoch(model: ActLoc, batches, opt, sched, weights: torch.Tensor, cfg: TrainConfig, device: torch.device) -> dict:
    """One pass over the training batches; the epoch's loss, accuracy, throughput and learning rate."""
    model.train()
    t0, seen, total, correct, cells = time.perf_counter(), 0, 0.0, 0.0, 0
    for batch in batches:
        b = _batch_to(batch, device)
        y = targets(batch, cfg).to(device)
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            logits = model(b)
        loss = torch.nn.functional.cross_entropy(logits.float(), y, weight=weights.to(device))
        if cfg.selection_loss:
            loss = loss + cfg.selection_loss * selection_loss(logits.float(), b["label"], cfg)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        seen += len(y)
        total += float(loss.detach()) * y.numel()
        correct += float((logits.argmax(1) == y).sum())
        cells += y.numel()
    secs = time.perf_counter() - t0
    return {"train_loss": total / cells, "train_accuracy": correct / cells, "samples_per_s": seen / secs, "lr": sched.get_last_lr()[0]}


def main(cfg: TrainConfig = TrainConfig(), resume: bool = False, progress=None, on_epoch=None) -> dict:
    """Train into the registry; returns meta.json's content. ``resume`` continues from last.pt of the same run folder."""
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    device = resolve_device(cfg.device)
    out = run_dir(cfg)
    ck = _existing_run(out, cfg, resume, device)
    sample = sample_config(cfg)
    v = open_version(Path(cfg.root), cfg.version)  # once, for both sets and the run's meta
    train_ds = VersionDataset(v.root, v, cfg.split, sample)
    val_ds = VersionDataset(v.root, v, cfg.val_split, replace(sample, rotate=False))  # every trained level: the test's mix
    if not len(train_ds) or not len(val_ds):
        sizes = f"split {cfg.split!r} has {len(train_ds)} samples, {cfg.val_split!r} {len(val_ds)}"
        raise InputError(f"version {cfg.version}", f"{sizes}; both must be non-empty", "Pick splits that hold scenes (`actloc dataset show`).")
    rows, cols = train_ds[0]["label"].shape
    mcfg = model_config(cfg, rows, cols, train_ds.camera if cfg.visibility or cfg.matchable else None)
    model = ActLoc(mcfg).to(device)
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    gen = torch.Generator().manual_seed(cfg.seed)
    pin = device.type == "cuda"
    loader = DataLoader(train_ds, batch_size=cfg.batch_size, shuffle=True, collate_fn=collate, generator=gen, num_workers=cfg.workers, pin_memory=pin)
    val_loader = DataLoader(val_ds, batch_size=cfg.batch_size, collate_fn=collate, num_workers=cfg.workers, pin_memory=pin)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, _lr_lambda(cfg.epochs * len(loader), cfg.warmup))
    weights = class_weights(train_ds, cfg)
    history: list[dict] = []
    start, best, best_key, prev_best_epoch = 0, -1.0, None, None
    out.mkdir(parents=True, exist_ok=True)
    if ck is not None:
        start, best, history, best_key, prev_best_epoch = _restore(ck, model, opt, sched, gen, device)
    meta = _run_meta(cfg, v, mcfg, model, weights, device)
    if prev_best_epoch is not None:
        meta["best_epoch"] = prev_best_epoch
    if start:  # resumed (a finished run resumes to nothing and reports what it has)
        meta |= {"epochs_done": start, "best_val_selection_success": best, "metrics": history}
    for epoch in range(start, cfg.epochs):
        train_ds.set_epoch(epoch)
        row = {"epoch": epoch} | train_epoch(model, progress(loader, epoch) if progress else loader, opt, sched, weights, cfg, device)
        val = validate(model, val_loader, cfg, weights, device)
        row |= {f"val_{k}": v for k, v in val.items()}
        history.append(row)
        key = (val["selection_success"], -val["loss"])  # ties (a saturated selection) go to the lower validation loss
        improved = best_key is None or key > best_key
        if improved:
            best_key, best = key, val["selection_success"]
            meta["best_epoch"] = epoch
        meta |= {"epochs_done": epoch + 1, "best_val_selection_success": best, "metrics": history}
        state = {
            "model": model.state_dict(), "optimizer": opt.state_dict(), "scheduler": sched.state_dict(), "generator": gen.get_state(),
            "torch_rng": torch.get_rng_state(), "cuda_rng": torch.cuda.get_rng_state(device) if device.type == "cuda" else None,
            "epoch": epoch, "best": best, "best_key": best_key, "history": history,
            "train_config": config_dict(cfg), "model_config": asdict(mcfg), "meta": dict(meta),
        }  # fmt: skip
        if improved:
            registry.save(state, out / "best.pt")
        registry.save(state, out / "last.pt")
        write_json(out / "meta.json", meta, indent=1)
        if on_epoch:
            on_epoch(row)
    meta["checkpoint"] = str(out / "best.pt")
    write_json(out / "meta.json", meta, indent=1)
    plot_curves(history, out / "curves.png")
    return meta


def config_dict(cfg: TrainConfig) -> dict:
    return json.loads(json.dumps(asdict(cfg)))


def plot_curves(history: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not history:
        return
    ep = [h["epoch"] for h in history]
    fig, ax = plt.subplots(1, 2, figsize=(9, 3.2))
    ax[0].plot(ep, [h["train_loss"] for h in history], label="train")
    ax[0].plot(ep, [h["val_loss"] for h in history], label="val")
    ax[0].set(xlabel="epoch", ylabel="weighted CE", title="loss")
    ax[1].plot(ep, [h["val_selection_success"] for h in history], label="argmax viewpoint")
    ax[1].plot(ep, [h["val_random"] for h in history], "--", label="random viewpoint")
    ax[1].plot(ep, [h["val_upper_bound"] for h in history], ":", label="upper bound")
    ax[1].set(xlabel="epoch", ylabel="success", title="validation selection", ylim=(0, 1.02))
    for a in ax:
        a.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
