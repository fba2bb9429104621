"""The shared command-line entry of the studies (``flowctl study NAME``)."""

from __future__ import annotations

import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any


def study_main(name: str, load_config: Callable[[Any], Any],
               run_study: Callable[[Any, Any, bool], dict[str, Any]], config: Any,
               out: str | os.PathLike | None, resume: bool, *, units: str) -> int:
    """Check the configuration, run the study, print where its report is.

    Parameters
    ----------
    name : str
        Study name (``runs/<name>`` is the default run directory).
    load_config : callable
        ``load_config(config)``; raises ValueError for a rejected configuration.
    run_study : callable
        ``run_study(config, out, resume) -> metrics`` with ``wall_time_s`` and
        ``flow_time_units``.
    config : None, str or path
        TOML file or preset name.
    out : path-like or None
        Run directory.
    resume : bool
        Reuse finished steps.
    units : str
        Name of the simulated time units in the summary line.

    Returns
    -------
    int
        Exit code: 0 on success, 2 for a rejected configuration (checked before anything
        runs).
    """
    try:
        load_config(config)
    except ValueError as exc:
        print(f"flowctl study {name}: {exc}", file=sys.stderr)
        return 2
    metrics = run_study(config, out, resume)
    root = Path(out if out is not None else f"runs/{name}")
    print(f"report: {root / 'report.md'}  ({metrics['wall_time_s']:.0f} s wall, "
          f"{metrics['flow_time_units']:.0f} {units})")
    return 0
