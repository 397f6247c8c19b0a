"""Read throughput of the training reader: samples/s from disk through a DataLoader, 0 vs 2 workers,
cold (first epoch, scenes read from Zarr) and warm (scene cache hit).

    .venv/bin/python -m benchmarks.dataset --root ROOT --version NAME [--split train] [--batch 16]

Make a version first: `actloc label ...`, `actloc dataset write ...`, `actloc dataset publish ...`.
"""

from __future__ import annotations

import argparse
import time

import torch

from model.inputs import SampleConfig, VersionDataset, collate
from model.reports.tables import print_table


def _rate(ds: VersionDataset, workers: int, batch: int, epochs: int = 2) -> list[float]:
    dl = torch.utils.data.DataLoader(ds, batch_size=batch, shuffle=True, collate_fn=collate, num_workers=workers, persistent_workers=workers > 0)
    rates = []
    for _ in range(epochs):
        t, n = time.perf_counter(), 0
        for b in dl:
            n += len(b["scene_id"])
        rates.append(n / (time.perf_counter() - t))
    return rates


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--root", required=True)
    ap.add_argument("--version", required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--batch", type=int, default=16)
    a = ap.parse_args()
    torch.manual_seed(0)
    rows = []
    base = None
    for workers in (0, 2):
        ds = VersionDataset(a.root, a.version, a.split, SampleConfig())
        cold, warm = _rate(ds, workers, a.batch)
        base = base or warm
        rows.append((f"{workers} workers, first epoch (samples/s, {len(ds)} samples)", cold, ""))
        rows.append((f"{workers} workers, second epoch (samples/s)", warm, f"{warm / base:.2f}x"))
    print_table(rows, f"figure (DataLoader, batch {a.batch})", digits=1)


if __name__ == "__main__":
    main()
