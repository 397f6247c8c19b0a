"""What every command shares: its options, JSON-or-human output, list parsing, progress bars."""

from __future__ import annotations

import argparse
import json
import sys


def add_common(p: argparse.ArgumentParser, scene: bool = True) -> None:
    p.add_argument("--json", action="store_true", help="print a one-line JSON summary on stdout")
    if scene:
        p.add_argument("--up", default="auto", help="up axis of the mesh: auto (y for glb/gltf, else z), x, y, z, -y, ...")
        p.add_argument("--unit-scale", type=float, default=1.0, help="multiply coordinates into metres (0.01 for cm)")


def emit(args, summary: dict, human: str) -> None:
    if args.json:
        print(json.dumps(summary, default=float))
    else:
        print(human)


def int_list(text: str) -> tuple[int, ...]:
    try:
        return tuple(int(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated integers such as 0,30,60, got {text!r}") from None


def bar(desc: str, unit: str):
    """A tqdm progress bar on stderr (off when stderr is no terminal): ``bar(...)(iterable, total)``."""
    from tqdm import tqdm

    return lambda it, total=None: tqdm(it, total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, disable=None)
