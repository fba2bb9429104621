"""Command line: ``flowctl study NAME [--config FILE|PRESET] [--out DIR] [--resume]``."""

from __future__ import annotations

import argparse
import sys


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``flowctl`` command."""
    parser = argparse.ArgumentParser(prog="flowctl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    study = sub.add_parser("study", help="run a controller-design study and write its report")
    study.add_argument("name", choices=["blasius", "cylinder"], help="which study")
    study.add_argument("--config", default=None, help="TOML file or preset name (e.g. 'quick')")
    study.add_argument("--out", default=None, help="run directory (default runs/<name>)")
    study.add_argument("--resume", action="store_true", help="reuse finished runs in --out")
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the process exit code."""
    args = build_parser().parse_args(argv)
    if args.command == "study":
        if args.name == "blasius":
            from flowctl.cases.blasius.study import main as study_main

            return study_main(config=args.config, out=args.out, resume=args.resume)
        if args.name == "cylinder":
            from flowctl.cases.cylinder.study import main as cylinder_main

            return cylinder_main(config=args.config, out=args.out, resume=args.resume)
    return 2


if __name__ == "__main__":
    sys.exit(main())
