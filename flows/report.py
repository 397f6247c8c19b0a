"""Markdown for the build summary artifact (and the CLI's human output)."""

from __future__ import annotations

from model.reports.formatting import pct
from pipeline.contract import HEADLINE


def build_markdown(r: dict) -> str:
    lines = [
        f"# Dataset build: {r['version'] or 'nothing published'}",
        "",
        f"Root `{r['root']}` · {r['scenes']} scenes: **{r['ok']} built**, {r['skipped']} already built, **{len(r['failed'])} failed** · "
        f"{r['tasks']} tasks ({r['cached_tasks']} reused from cache) · {r['seconds']:.0f} s · code {r['code_version']}",
        "",
    ]
    ds = r.get("dataset")
    if ds:
        lines += [
            f"Version `{ds['name']}`: {ds['scenes']} scenes, {ds['waypoints']} waypoints, {ds['viewpoints']} viewpoints; splits "
            + ", ".join(f"{k} {v}" for k, v in ds["splits"].items()),
            "",
            "| threshold | success rate | upper bound |",
            "|---|---|---|",
        ]
        lines += [f"| {k} | {pct(v, ' %')} | {pct(ds.get('upper_bound', {}).get(k), ' %')} |" for k, v in ds["success_rate"].items()]
        lines.append("")
    if r["failed"]:
        lines += ["## Failed scenes", "", "| scene | source | stage | reason |", "|---|---|---|---|"]
        lines += [f"| {f['scene']} | `{f['source']}` | {f['stage']} | {f['reason'].replace('|', '/')} |" for f in r["failed"]]
        lines.append("")
    lines += ["## Time per stage (worker seconds, work done in this run)", "", "| stage | seconds |", "|---|---|"]
    lines += [f"| {k} | {v:.1f} |" for k, v in r["stage_seconds"].items()]
    lines += ["", "## Scenes", "", f"| scene | status | success {HEADLINE} | upper bound | shard |", "|---|---|---|---|---|"]
    for s in r["per_scene"]:
        sr, ub = (s.get("success_rate") or {}).get(HEADLINE), (s.get("upper_bound") or {}).get(HEADLINE)
        lines.append(f"| {s['scene']} | {s['status']} | {pct(sr, ' %')} | {pct(ub, ' %')} | `{s['shard'].rsplit('/', 1)[-1] if s['shard'] else ''}` |")
    return "\n".join(lines) + "\n"
