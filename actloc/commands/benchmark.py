"""`actloc benchmark`: the benchmark's chain as the Prefect flow `benchmark` (flows/benchmark.py), locally; every step
already done is skipped, so a stopped benchmark resumes (hours of CPU: docs/benchmark.md)."""

from __future__ import annotations

from actloc.common import add_common, emit, name_list


def run(args) -> int:
    from flows.benchmark import BenchmarkConfig, steps

    cfg = BenchmarkConfig(**({"epochs": args.epochs} if args.epochs else {}), **({"recipes": args.recipes} if args.recipes else {}))
    if args.list:
        rows = [(s.name, "done" if s.done() else "to do") for s in steps(cfg)]
        emit(args, {"steps": dict(rows)}, "\n".join(f"{n:<24} {state}" for n, state in rows))
        return 0
    from flows.environment import local_prefect_env

    local_prefect_env()
    from flows.benchmark import benchmark

    done = benchmark(cfg, tuple(args.only or ()))
    emit(args, {"steps": done}, "\n".join(f"{n:<24} {state}" for n, state in done.items()))
    return 0


def register(sub) -> None:
    b = sub.add_parser("benchmark", help="the benchmark's chain as a Prefect flow: sealed split, training homes, recipe, one scoring per track, release")
    b.add_argument("--list", action="store_true", help="print the steps and which are done, run nothing")
    b.add_argument("--only", type=name_list, help="run these steps alone (comma-separated names from --list), still in order")
    b.add_argument("--recipes", help="candidate recipes, indices into model.protocol.recipes.RECIPES (default 1,6,16,18,19,20)")
    b.add_argument("--epochs", type=int, help="epochs per candidate (default 8)")
    add_common(b, scene=False)
    b.set_defaults(fn=run)
