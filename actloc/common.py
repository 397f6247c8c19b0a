"""What every command shares: its options, JSON-or-human output, list parsing, progress bars."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path


def add_common(p: argparse.ArgumentParser, scene: bool = True) -> None:
    p.add_argument("--json", action="store_true", help="print a one-line JSON summary on stdout")
    if scene:
        p.add_argument("--up", default=None, help="up axis of the mesh: auto (y for glb/gltf, else z), x, y, z, -y, ... (default: the map's, else auto)")
        p.add_argument("--unit-scale", type=float, default=None, help="multiply coordinates into metres, 0.01 for cm (default: the map's, else 1)")


def scene_frame(args, map_dir: Path | None = None) -> tuple[str, float]:
    """--up and --unit-scale; where a map is given, what it was built with unless told (a map of a mesh in centimetres
    labelled in metres fails every view, and would not say why), and an error where told otherwise."""
    up, scale = args.up, args.unit_scale
    config = Path(map_dir) / "config.json" if map_dir is not None else None
    if config is None or not config.is_file():
        return up or "auto", 1.0 if scale is None else scale
    built = json.loads(config.read_text())
    m_up, m_scale = str(built.get("up", "auto")), float(built.get("unit_scale", 1.0))
    if (scale is not None and scale != m_scale) or (up not in (None, "auto") and m_up != "auto" and up != m_up):
        from pipeline.errors import InputError

        raise InputError(
            "--up/--unit-scale",
            f"are {up or 'auto'} / {scale if scale is not None else m_scale}, but {map_dir} was built with {m_up} / {m_scale}",
            "Leave them out to use the map's.",
        )
    return (up if up not in (None, "auto") else m_up), m_scale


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


def name_list(text: str) -> tuple[str, ...]:
    return tuple(x.strip() for x in text.split(",") if x.strip())


def _checked(convert, ok, what: str):
    """An argparse type: ``convert`` the text, then ``ok`` or a usage error (exit 2) that says what is expected."""

    def parse(text: str):
        try:
            value = convert(text)
        except (ValueError, argparse.ArgumentTypeError):
            value = None
        if value is None or not ok(value):
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
        return value

    parse.__name__ = what  # argparse names the type in its messages
    return parse


def _finite(v: float) -> bool:
    return math.isfinite(v)


positive_int = _checked(int, lambda v: v >= 1, "an integer >= 1")
count = _checked(int, lambda v: v >= 0, "an integer >= 0")
finite = _checked(float, _finite, "a finite number")
positive = _checked(float, lambda v: _finite(v) and v > 0, "a number > 0")
nonnegative = _checked(float, lambda v: _finite(v) and v >= 0, "a number >= 0")
pitch_deg = _checked(float, lambda v: _finite(v) and -90.0 <= v <= 90.0, "a pitch in degrees within [-90, 90]")
MAX_COUNT_WEIGHT = 1e4  # beyond it the weighted odds are max-visibility's order to the last digit: a larger W says nothing new
count_weight = _checked(float, lambda v: _finite(v) and 0 <= v <= MAX_COUNT_WEIGHT, f"a number in [0, {MAX_COUNT_WEIGHT:g}]")
fraction = _checked(float, lambda v: 0 <= v <= 1, "a fraction in 0..1")
hfov = _checked(float, lambda v: 0 < v < 180, "a horizontal field of view in degrees, 0 < HFOV < 180")
port = _checked(int, lambda v: 0 <= v <= 65535, "a port 0..65535 (0: any free one)")
json_object = _checked(json.loads, lambda v: isinstance(v, dict), "a JSON object such as '{\"grid\": [6, 18]}'")
sparsity_level = _checked(int, lambda v: 1 <= v <= 99, "a sparsity level in percent, 1..99")
percent_list = _checked(int_list, lambda v: all(0 <= x < 100 for x in v), "sparsity percentages 0..99, comma-separated, such as 0,30,60")


def bar(desc: str, unit: str):
    """A tqdm progress bar on stderr (off when stderr is no terminal): ``bar(...)(iterable, total)``."""
    from tqdm import tqdm

    return lambda it, total=None: tqdm(it, total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, disable=None)


def add_count_weight(p: argparse.ArgumentParser, answers: bool = True) -> None:
    """--count-weight: ActLoc's val-chosen test-time weight, the same flag wherever ActLoc answers. ``answers``: the
    command answers a user (predict, plan): by default the model's own weight; else (a scoring) 0 unless given."""
    default = "0: the network's own answer; given, the answer is named actloc_counted, a score" if answers else "0: none"
    p.add_argument("--count-weight", type=count_weight, default=None if answers else 0.0, metavar="W",
                   help="ActLoc's odds times ((1 + n) / (1 + n_max)) ** W, n the landmarks in a cell's view, n_max the most any "
                        f"cell sees; W chosen on val by benchmarks.tta (default {default}; make's COUNT_WEIGHT)")  # fmt: skip
