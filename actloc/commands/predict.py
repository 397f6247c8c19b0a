"""`actloc predict`: LocMaps for waypoints of a map (probabilities as npy and zarr, heatmap PNGs)."""

from __future__ import annotations

from pathlib import Path

from actloc.common import add_common, add_count_weight, bar, emit, positive, positive_int


def run(args) -> int:
    from model.methods import predict

    opts = dict(batch_size=args.batch_size, pngs=0 if args.no_png else args.pngs, device=args.device, progress=bar("predict", "waypoint"),
                allow_off_map=args.allow_off_map, colmap=args.colmap, up=args.up, scale=args.scale, count_weight=args.count_weight)  # fmt: skip
    s = predict.main(args.model, args.map, args.waypoints, args.out, method=args.method, **opts)
    human = f"LocMaps of {s['waypoints']} waypoints ({s['grid'][0]}x{s['grid'][1]}) in {s['out']}, {s['ms_per_waypoint']} ms/waypoint; poses in {s['estimate']}"
    emit(args, s, human)
    return 0


def register(sub) -> None:
    pr = sub.add_parser("predict", help="LocMaps for waypoints of a map: probabilities (npy, zarr) and heatmap PNGs")
    pr.add_argument("--model", type=Path, help="checkpoint (best.pt of a registry run); default: the pretrained model (models/pretrained)")
    pr.add_argument("--method", help="instead of --model: a registered method that needs no training data (max_visibility, fif)")
    pr.add_argument("--map", type=Path, help="map folder (actloc map build or map import)")
    pr.add_argument("--colmap", type=Path, help="instead of --map: a COLMAP sparse model folder (bin or txt), imported into OUT/map")
    pr.add_argument("--up", default="auto", help="with --colmap: the model's up axis (default auto: from its cameras)")
    pr.add_argument("--scale", type=positive, default=1.0, help="with --colmap: model units to metres (default 1)")
    pr.add_argument("--waypoints", type=Path, required=True, help=".npy, .txt/.csv (x y z, or the challenge's id x y z, per row) or .parquet (x, y, z)")
    pr.add_argument("--out", type=Path, required=True)
    pr.add_argument("--batch-size", type=positive_int, default=16)
    pr.add_argument("--device", default="cpu")
    pr.add_argument("--no-png", action="store_true", help="no heatmap PNGs")
    pr.add_argument(
        "--pngs",
        type=positive_int,
        default=100,
        help="heatmap PNGs of at most this many waypoints, the first ones (default 100; the LocMaps of all are in locmaps.npy)",
    )
    add_count_weight(pr)
    pr.add_argument("--allow-off-map", action="store_true", help="predict waypoints off the map too (flagged in summary.json), instead of refusing them")
    add_common(pr, scene=False)
    pr.set_defaults(fn=run)
