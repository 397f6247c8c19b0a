"""The README's results table, written from the committed results.json of the sealed test split's tracks
(``benchmarks/results/sealed/<track>/results.json``), so the figures a reader meets first are the reports' own.

``python -m model.reports.readme`` rewrites the table between the README's two markers; ``--check`` exits 1 when the
README's table is not what the results say (a test runs it).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from model.provenance import REPO
from pipeline import atomic
from pipeline.contract import HEADLINE

from .formatting import pct
from .tracks import cell, methods_in

BEGIN = "<!-- results table: written by `python -m model.reports.readme`; do not edit by hand -->"
END = "<!-- end of results table -->"
SEALED = Path("benchmarks/results/sealed")
ORDER = ("procedural", "catalog", "real-stress")  # the columns' order; another track follows them, by name
LEVEL = "0"  # the headline sparsity level; the reports hold the others


def tracks(repo: Path = REPO) -> dict[str, dict]:
    """Every sealed track's results.json, in the columns' order."""
    found = {f.parent.name: f for f in (repo / SEALED).glob("*/results.json")}
    names = [n for n in ORDER if n in found] + sorted(set(found) - set(ORDER))
    return {n: json.loads(found[n].read_text()) for n in names}


def table(results: dict[str, dict], level: str = LEVEL, key: str = HEADLINE) -> str:
    """Success per method and track at ``level`` % sparsity and threshold ``key``, each with its interval."""
    per = {n: r["levels"].get(level) for n, r in results.items()}
    head = [f"{n} ({lv['scenes']} homes, {lv['waypoints']} waypoints)" if lv else n for n, lv in per.items()]
    lines = ["| method | " + " | ".join(head) + " |", "|---" * (1 + len(per)) + "|"]
    for m in methods_in(results, level):
        lines.append(f"| {m} | " + " | ".join(cell(lv, m, key) for lv in per.values()) + " |")
    lines.append("| upper bound | " + " | ".join(pct(lv["upper_bound"][key]) if lv else "–" for lv in per.values()) + " |")
    sources = ", ".join(f"[{n}]({SEALED.as_posix()}/{n}/report.md)" for n in results)
    lines += ["", f"Success at {key}, {level} % sparsity, 95 % interval (bootstrap over homes, then waypoints); reports: {sources}."]
    return "\n".join(lines)


def replaced(readme: str, body: str) -> str:
    """``readme`` with ``body`` between the markers; ValueError when they are missing or out of order."""
    start, end = readme.find(BEGIN), readme.find(END)
    if start < 0 or end < start:
        raise ValueError(f"README.md needs the two marker lines, in order:\n{BEGIN}\n{END}")
    return readme[: start + len(BEGIN)] + "\n" + body + "\n" + readme[end:]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m model.reports.readme", description=__doc__.split("\n\n")[0])
    ap.add_argument("--readme", type=Path, default=REPO / "README.md")
    ap.add_argument("--check", action="store_true", help="exit 1 when the README's table differs from the results")
    args = ap.parse_args(argv)
    text = args.readme.read_text()
    new = replaced(text, table(tracks()))
    if args.check:
        if new != text:
            print(f"{args.readme}: its results table is not the committed results'; run python -m model.reports.readme", file=sys.stderr)
            return 1
        return 0
    if new != text:
        atomic.write_text(args.readme, new)
    print(f"results table: {args.readme}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
