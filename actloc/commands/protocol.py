"""`actloc protocol recipe|curve|release`: the protocol's steps that make the benchmark's results (docs/protocol.md):
the recipe chosen on val, the learning curve, the chosen run released as the pretrained model with its fitted baselines."""

from __future__ import annotations

from pathlib import Path

from actloc.common import add_common, bar, emit, nonnegative


def run(args) -> int:
    if args.protocol_cmd == "recipe":
        from model.protocol import recipes

        chosen = recipes.main(args)  # it sets torch's threads from OMP_NUM_THREADS, as the curve does
        emit(args, {"recipe": chosen["recipe"], "name": chosen["name"], "out": str(args.out / "recipe.json")}, f"chosen: {chosen['recipe']}")
        return 0
    if args.protocol_cmd == "curve":
        from model.protocol import learning_curve

        return learning_curve.main(args, bar=bar)
    from model.protocol import release

    out = release.publish(args.run, args.recipe, args.count_weight)
    emit(args, {"pretrained": str(out)}, f"pretrained model: {out}")
    return 0


def _recipe(p) -> None:
    from model.protocol.recipes import LEVELS

    p.add_argument("--root", default="data/benchmark", help="dataset root of the training version (default %(default)s)")
    p.add_argument("--version", default="benchmark", help="the version the candidates train on (default %(default)s)")
    p.add_argument("--recipes", help="comma-separated indices into model.protocol.recipes.RECIPES (default: all)")
    p.add_argument("--epochs", type=int, default=15)
    p.add_argument("--registry", default="models/benchmark", help="where the candidates' runs go (default %(default)s)")
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"), help="where recipe.json and recipes.txt go (default %(default)s)")
    p.add_argument("--levels", default=",".join(map(str, LEVELS)), help="sparsity levels to train and choose on (default %(default)s)")
    p.add_argument("--val-track", action="append", default=[], help="NAME=ROOT:VERSION: choose on these versions' val splits (repeatable)")
    p.add_argument("--own-val-track", metavar="NAME",
                   help="count the training version's own val split as a track of this name (its figure is the epoch's: a model is never scored "
                        "on homes it was validated on elsewhere)")  # fmt: skip


def _curve(p) -> None:
    p.add_argument("--root", type=Path, required=True, help="dataset root of the training homes")
    p.add_argument("--version", required=True, help="version whose train split the subsets are drawn from")
    p.add_argument("--recipe", type=Path, default=Path("benchmarks/results/recipe.json"), help="the chosen recipe (default %(default)s)")
    p.add_argument("--test-track", action="append", default=[], help="NAME=ROOT:VERSION: score on its --split (repeatable)")
    p.add_argument("--split", default="val", help="the tracks' split each point is scored on (default val: the sealed test split is scored once)")
    p.add_argument("--point-of", type=int, metavar="K", help="print the K-home point's run folder and subset version, train nothing")
    p.add_argument("--sizes", default="5,10,20,40", help="training homes per point (default %(default)s)")
    p.add_argument("--levels", help="sparsity levels to score (default: the recipe's)")
    p.add_argument("--lwl-epochs", type=int, default=300)
    p.add_argument("--registry", type=Path, default=Path("models/curve"))
    p.add_argument("--reports", type=Path, default=Path("reports/learning_curve"))
    p.add_argument("--out", type=Path, default=Path("benchmarks/results"))
    p.add_argument("--log", type=Path, default=Path("benchmarks/results/test_log.tsv"))
    p.add_argument("--predict-at", type=float, default=90)
    p.add_argument("--tta", type=int, nargs=2, default=(1, 1), metavar=("DRAWS", "TURNS"), help="ActLoc's test-time averaging (benchmarks.tta)")
    p.add_argument("--count-weight", type=nonnegative, default=0.0, help="ActLoc's count weight, chosen on val (benchmarks.tta; default 0: none)")


def _release(p) -> None:
    p.add_argument("--run", type=Path, required=True, help="the registry run folder (holding best.pt and meta.json)")
    p.add_argument("--recipe", type=Path, required=True, help="the recipe file the run was trained from")
    p.add_argument("--count-weight", type=nonnegative, default=0.0, help="the test-time count weight val chose for it (default 0: none)")


def register(sub) -> None:
    pr = sub.add_parser("protocol", help="the protocol's steps: choose a recipe on val, the learning curve, release the pretrained model")
    ops = pr.add_subparsers(dest="protocol_cmd", required=True)
    for name, what, add in (
        ("recipe", "train the candidate recipes on a version and choose one on val (recipe.json, recipes.txt)", _recipe),
        ("curve", "the learning curve: the chosen recipe and LWL on nested subsets of the train homes", _curve),
        ("release", "copy a run over the pretrained model and fit its learned baselines beside it", _release),
    ):
        p = ops.add_parser(name, help=what, description=what)
        add(p)
        add_common(p, scene=False)
        p.set_defaults(fn=run)
