"""Several evaluation tracks side by side: one table per sparsity level with every method's success and interval
on each track (procedural test homes, real test homes, ...), and ActLoc's paired difference to each method.

Reads the ``results.json`` that `actloc evaluate` writes per track; nothing is recomputed, so a track's figures
here are its report's. ``python -m model.reports.tracks procedural=reports/.../results.json real=.../results.json --out F``.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline import atomic
from pipeline.contract import HEADLINE

from .formatting import pct, signed_points

SKIP = ("fif_",)  # FIF's variants: FIF stands for the one chosen on val


def methods_in(tracks: dict[str, dict], level: str) -> list[str]:
    names: list[str] = []
    for res in tracks.values():
        for m in res["levels"].get(level, {}).get("methods", {}):
            if m not in names and not m.startswith(SKIP):
                names.append(m)
    return names


def cell(lv: dict | None, m: str, key: str) -> str:
    if not lv or m not in lv["methods"]:
        return "–"
    v, ci = lv["methods"][m][key], lv.get("ci", {}).get(m, {}).get(key)
    return f"{pct(v)} [{pct(ci[0])}, {pct(ci[1])}]" if ci else pct(v)


def _paired(lv: dict | None, m: str, key: str) -> str:
    d = (lv or {}).get("paired", {}).get(m, {}).get(key)
    return signed_points(d) if d else "–"


def markdown(tracks: dict[str, dict], key: str = HEADLINE) -> str:
    """The side-by-side report of ``tracks`` (name -> results.json) at threshold ``key``."""
    names = list(tracks)
    levels = list(dict.fromkeys(lv for res in tracks.values() for lv in res["levels"]))
    lines = [f"# ActLoc on {len(names)} tracks: {', '.join(names)}", ""]
    for n, res in tracks.items():
        lv0 = res["levels"][next(iter(res["levels"]))]
        ckpt = ", ".join(res.get("checkpoints", [])) or "none"
        lines.append(f"- **{n}**: version `{res['version']}`, split {res['split']}, {lv0['scenes']} scenes, {lv0['waypoints']} waypoints per level;"
                     f" ActLoc = {ckpt}; report {res.get('report', '')}")  # fmt: skip
    lines += ["", f"Success at {key} (95 % interval from a bootstrap over scenes, then waypoints); paired: ActLoc minus the method on the",
              "same waypoints, in points (> 0: ActLoc is better).", ""]  # fmt: skip
    for level in levels:
        per = {n: tracks[n]["levels"].get(level) for n in names}
        head = [*names, *(f"ActLoc − method, {n}" for n in names)]
        lines += [f"## Sparsity {level} %", "", "| method | " + " | ".join(head) + " |"]
        lines.append("|---" * (1 + 2 * len(names)) + "|")
        for m in methods_in(tracks, level):
            lines.append(f"| {m} | " + " | ".join(cell(per[n], m, key) for n in names) + " | " + " | ".join(_paired(per[n], m, key) for n in names) + " |")
        ub = " | ".join(pct(per[n]["upper_bound"][key]) if per[n] else "–" for n in names)
        lines += [f"| upper bound | {ub} |" + " |" * len(names), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> Path:
    ap = argparse.ArgumentParser(prog="python -m model.reports.tracks", description=__doc__.split("\n\n")[0])
    ap.add_argument("tracks", nargs="+", help="NAME=results.json, one per track, in the order of the columns")
    ap.add_argument("--out", required=True, type=Path, help="the markdown file to write")
    args = ap.parse_args(argv)
    tracks = {}
    for t in args.tracks:
        name, sep, path = t.partition("=")
        if not sep or not Path(path).is_file():
            ap.error(f"{t!r}: give NAME=PATH of an existing results.json")
        tracks[name] = json.loads(Path(path).read_text())
    atomic.write_text(args.out, markdown(tracks))
    print(f"tracks report: {args.out}")
    return args.out


if __name__ == "__main__":
    main()
