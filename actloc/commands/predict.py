"""`actloc predict`: LocMaps for waypoints of a map (probabilities as npy and zarr, heatmap PNGs)."""

from __future__ import annotations

from pathlib import Path

from actloc.common import add_common, emit, positive_int


def run(args) -> int:
    from model import predict

    opts = dict(batch_size=args.batch_size, pngs=not args.no_png, device=args.device, allow_off_map=args.allow_off_map)
    s = predict.main(args.model, args.map, args.waypoints, args.out, method=args.method, **opts)
    emit(args, s, f"LocMaps of {s['waypoints']} waypoints ({s['grid'][0]}x{s['grid'][1]}) in {s['out']}, {s['ms_per_waypoint']} ms/waypoint")
    return 0


def register(sub) -> None:
    pr = sub.add_parser("predict", help="LocMaps for waypoints of a map: probabilities (npy, zarr) and heatmap PNGs")
    pr.add_argument("--model", type=Path, help="checkpoint (best.pt of a registry run)")
    pr.add_argument("--method", help="instead of --model: a registered method that needs no training data (max_visibility, fif)")
    pr.add_argument("--map", type=Path, required=True, help="map folder (actloc map build)")
    pr.add_argument("--waypoints", type=Path, required=True, help=".npy, .txt/.csv (x y z per row) or .parquet (x, y, z)")
    pr.add_argument("--out", type=Path, required=True)
    pr.add_argument("--batch-size", type=positive_int, default=16)
    pr.add_argument("--device", default="cpu")
    pr.add_argument("--no-png", action="store_true")
    pr.add_argument("--allow-off-map", action="store_true", help="predict waypoints off the map too (flagged in summary.json), instead of refusing them")
    add_common(pr, scene=False)
    pr.set_defaults(fn=run)
