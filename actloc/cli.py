"""The `actloc` command line. Every subcommand prints a one-line JSON summary on stdout with --json; logs go to stderr.

Exit codes: 0 ok, 2 bad input (the message names the input and the fix; with --json also as a JSON line on stdout),
3 a stage failed its quality gate.
Each command lives in actloc/commands/ and calls the stages module-qualified (``mapping.main(...)``); the
defaults of build, train and evaluate are the named presets of flows/presets.py.
"""

from __future__ import annotations

import argparse
import json
import logging
import sys

from actloc.commands import benchmark, build, dataset, evaluate, label, maps, plan, predict, protocol, render, scene, server, train

COMMANDS = (scene, render, maps, label, build, server, train, predict, evaluate, plan, dataset, protocol, benchmark)


class Parser(argparse.ArgumentParser):
    """argparse's usage errors (exit 2) also as the JSON line on stdout that --json promises."""

    json_output = False  # set by main from the command line

    def error(self, message: str):
        if Parser.json_output:
            print(json.dumps({"error": f"{self.prog}: {message}", "input": self.prog, "problem": message, "fix": f"see {self.prog} --help"}))
        super().error(message)


def build_parser() -> argparse.ArgumentParser:
    ap = Parser(prog="actloc", description="ActLoc: active viewpoint selection for visual localization.")
    ap.add_argument("-v", "--verbose", action="store_true", help="log more (to stderr)")
    sub = ap.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return ap


def _fix_for(errno_: int | None) -> str:
    import errno

    from pipeline.errors import DISK_FULL_FIX

    if errno_ in (errno.ENOSPC, errno.EDQUOT):
        return DISK_FULL_FIX
    return "Check that the path exists, is the right kind (file or folder) and is writable."


def _bad_input(args, e) -> int:
    print(f"error: {e}", file=sys.stderr)
    if getattr(args, "json", False):
        print(json.dumps({"error": str(e), "input": e.what, "problem": e.problem, "fix": e.fix}))
    return 2


def main(argv: list[str] | None = None) -> int:
    from pipeline.errors import InputError, StageFailed

    argv = list(sys.argv[1:] if argv is None else argv)
    Parser.json_output = "--json" in argv
    args = build_parser().parse_args(argv)
    args.argv = argv
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, stream=sys.stderr, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("pipeline").setLevel(logging.DEBUG if args.verbose else logging.INFO)
    try:
        return args.fn(args)
    except InputError as e:
        return _bad_input(args, e)
    except OSError as e:  # a file or folder named on the command line that cannot be read or written
        if e.filename is None:
            raise
        return _bad_input(args, InputError(e.filename, f"cannot be used ({e.strerror or e})", _fix_for(e.errno)))
    except StageFailed as e:
        print(f"error: {e}", file=sys.stderr)
        if getattr(args, "json", False):
            print(json.dumps({"passed": False, "stage": e.stage, "reason": e.reason}))
        return 3


if __name__ == "__main__":
    sys.exit(main())
