"""The `actloc` command line. Every subcommand prints a one-line JSON summary on stdout with --json; logs go to stderr.

Exit codes: 0 ok, 2 bad input (the message names the input and the fix), 3 a stage failed its quality gate.
Each command lives in actloc/commands/ and calls the stages module-qualified (``mapping.main(...)``); the
defaults of build, train and evaluate are the named presets of flows/presets.py.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from actloc.commands import build, dataset, evaluate, label, maps, plan, predict, render, scene, server, train

COMMANDS = (scene, render, maps, label, build, server, train, predict, evaluate, plan, dataset)


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="actloc", description="ActLoc: active viewpoint selection for visual localization.")
    ap.add_argument("-v", "--verbose", action="store_true", help="log more (to stderr)")
    sub = ap.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return ap


def main(argv: list[str] | None = None) -> int:
    from pipeline.errors import InputError, StageFailed

    args = build_parser().parse_args(argv)
    args.argv = list(sys.argv[1:] if argv is None else argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("pipeline").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    try:
        return args.fn(args)
    except InputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except StageFailed as e:
        print(f"error: {e}", file=sys.stderr)
        if getattr(args, "json", False):
            print(json.dumps({"passed": False, "stage": e.stage, "reason": e.reason}))
        return 3


if __name__ == "__main__":
    sys.exit(main())
