"""The benchmark's figures per sparsity level from a results.json (default: the committed one): every method's
success at 0.25 m/2 deg with its interval, and ActLoc minus each method paired on the same waypoints.

    .venv/bin/python -m benchmarks.summary [benchmarks/results/results.json] [--threshold 0.25m/2deg]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from pipeline.contract import HEADLINE


def rows(res: dict, key: str) -> list[str]:
    out = []
    for lvl in sorted(res["levels"], key=int):
        L = res["levels"][lvl]
        out.append(f"level {lvl} % ({L['waypoints']} waypoints, {L['scenes']} scenes), success at {key}:")
        for m, v in L["methods"].items():
            if m.startswith("fif_"):
                continue
            lo, hi = L["ci"].get(m, {}).get(key, (float("nan"), float("nan")))
            d = L["paired"].get(m, {}).get(key)
            vs = f"   ActLoc - {m}: {100 * d['difference']:+.1f} [{100 * d['low']:+.1f}, {100 * d['high']:+.1f}]" if d else ""
            out.append(f"  {m:<16} {100 * v[key]:5.1f} [{100 * lo:5.1f}, {100 * hi:5.1f}]{vs}")
        lo, hi = L["ci"]["upper_bound"][key]
        out.append(f"  {'upper bound':<16} {100 * L['upper_bound'][key]:5.1f} [{100 * lo:5.1f}, {100 * hi:5.1f}]")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("results", nargs="?", type=Path, default=Path("benchmarks/results/results.json"))
    ap.add_argument("--threshold", default=HEADLINE)
    args = ap.parse_args()
    res = json.loads(args.results.read_text())
    p = res.get("provenance", {})
    print(f"{args.results}: version {res['version']}, commit {str(p.get('commit'))[:12]}{' (dirty)' if p.get('dirty') else ''}")
    print("\n".join(rows(res, args.threshold)))


if __name__ == "__main__":
    main()
