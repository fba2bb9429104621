"""Command line: ``flowctl study NAME [--config FILE|PRESET] [--out DIR] [--resume]
[--executor local|dask] [--scheduler ADDR] [--workers N] [--set KEY=VALUE ...]``.

``--executor``, ``--scheduler`` and ``--workers`` override the ``[run]`` table of the
configuration (``--scheduler`` alone implies ``--executor dask``); ``--set table.key=VALUE``
(repeatable) any key, VALUE read as a TOML value (``3``, ``1e-4``, ``true``, ``[0, 1]``,
``"text"``) or else taken as text, and checked like the key in a file. A user error (bad flag,
bad configuration, unknown preset, unusable output directory, unreachable scheduler) is
one line on stderr and exit code 2, before anything is written.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any, NoReturn

from flowctl.executor import KINDS, check_scheduler

STUDIES = ("blasius", "cylinder", "robustness", "drl")


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line on stderr (exit code 2)."""

    def error(self, message: str) -> NoReturn:
        text = " ".join(message.split())
        self.exit(2, f"{self.prog}: error: {text} (see --help)\n")


def _workers(text: str) -> int:
    try:
        n = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"must be an integer, got {text!r}") from None
    if n < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {n}")
    return n


def _scheduler(text: str) -> str:
    try:
        return check_scheduler(text, "--scheduler")
    except (TypeError, ValueError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _setting(text: str) -> tuple[list[str], Any]:
    """``'table.key=VALUE'`` -> (``['table', 'key']``, VALUE parsed as TOML, else text)."""
    import tomllib

    key, sep, raw = text.partition("=")
    parts = key.strip().split(".")
    if not sep or len(parts) < 2 or not all(p.strip() for p in parts):
        raise argparse.ArgumentTypeError(f"must be table.key=VALUE, got {text!r}")
    try:
        value = tomllib.loads(f"v = {raw.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()     # bare text, e.g. a path
    return [p.strip() for p in parts], value


def build_parser() -> argparse.ArgumentParser:
    """Return the argument parser of the ``flowctl`` command.

    Returns
    -------
    argparse.ArgumentParser
    """
    parser = _Parser(prog="flowctl", description=__doc__,
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    study = sub.add_parser("study", help="run a controller-design study and write its report")
    study.add_argument("name", choices=STUDIES, help="which study")
    study.add_argument("--config", default=None, help="TOML file or preset name (e.g. 'quick')")
    study.add_argument("--out", default=None, help="run directory (default runs/<name>)")
    study.add_argument("--resume", action="store_true", help="reuse finished runs in --out")
    study.add_argument("--executor", choices=KINDS, default=None,
                       help="run independent flow runs on local processes or a Dask cluster "
                            "(default: the config's run.executor)")
    study.add_argument("--scheduler", type=_scheduler, default=None, metavar="ADDR",
                       help="Dask scheduler address, e.g. tcp://10.0.0.5:8786 ('' starts a "
                            "local cluster); implies --executor dask")
    study.add_argument("--workers", type=_workers, default=None, metavar="N",
                       help="worker processes (local, or the local Dask cluster)")
    study.add_argument("--set", type=_setting, action="append", default=[], dest="settings",
                       metavar="KEY=VALUE",
                       help="set one configuration key, e.g. --set "
                            "compare.cylinder_run=runs/cylinder-tiny (repeatable)")
    return parser


def overrides(args: argparse.Namespace) -> dict[str, Any]:
    """The ``[run]`` settings the flags set, as a nested config mapping.

    Parameters
    ----------
    args : argparse.Namespace
        Parsed ``flowctl study`` arguments.

    Returns
    -------
    dict
        ``{'run': {...}, ...}`` (the ``--set`` keys merged with the ``[run]`` flags, the
        flags last) or ``{}`` when no flag is given.

    Raises
    ------
    ValueError
        ``--scheduler ADDR`` together with ``--executor local``; a ``--set`` key given
        twice, or both as a table and as a value.
    """
    out: dict[str, Any] = {}
    for parts, value in getattr(args, "settings", []) or []:
        node = out
        for p in parts[:-1]:
            node = node.setdefault(p, {})
            if not isinstance(node, dict):
                raise ValueError(f"--set {'.'.join(parts)}: {p!r} is set as a value")
        if parts[-1] in node:
            raise ValueError(f"--set {'.'.join(parts)} is given twice")
        node[parts[-1]] = value
    run: dict[str, Any] = {}
    if args.scheduler is not None:
        if args.scheduler and args.executor == "local":
            raise ValueError("--scheduler needs --executor dask, got --executor local")
        if args.executor is None:
            run["executor"] = "dask"
    if args.executor is not None:
        run["executor"] = args.executor
    if args.scheduler is not None:
        run["scheduler"] = args.scheduler
    if args.workers is not None:
        run["workers"] = args.workers
    if run:
        if not isinstance(out.setdefault("run", {}), dict):
            raise ValueError("--set run=... conflicts with the [run] flags")
        out["run"].update(run)
    return out


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the process exit code.

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        0 on success, 2 for a user error (one line on stderr), 3 when the executor failed
        during a run, 130 when interrupted.
    """
    try:
        args = build_parser().parse_args(argv)
    except SystemExit as exc:   # argparse: --help (0) or a one-line error (2)
        return int(exc.code or 0)
    if args.command != "study":  # pragma: no cover - argparse allows only 'study'
        return 2
    try:
        over = overrides(args)
    except ValueError as exc:
        print(f"flowctl study {args.name}: error: {exc}", file=sys.stderr)
        return 2
    config: Any = args.config
    if over:
        from flowctl.config import Overrides

        config = Overrides(args.config, over)
    if args.name == "blasius":
        from flowctl.cases.blasius.study import main as study_main
    elif args.name == "robustness":
        from flowctl.cases.robustness.pipeline import main as study_main
    elif args.name == "drl":
        from flowctl.cases.drl.pipeline import main as study_main
    else:
        from flowctl.cases.cylinder.study import main as study_main
    return study_main(config=config, out=args.out, resume=args.resume)


if __name__ == "__main__":
    sys.exit(main())
