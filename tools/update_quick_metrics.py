"""Regenerate the stored copies of the quick presets' metrics (``tests/data/``).

Usage::

    python tools/update_quick_metrics.py [--study blasius|cylinder|all] [--from-run DIR]

Runs ``flowctl study NAME --config quick`` into a temporary directory as the tests run it
(one BLAS thread, a fresh case cache), or reads ``DIR/metrics.json`` of a finished quick run
with ``--from-run`` (run it with ``OMP_NUM_THREADS=1``), and writes
``tests/data/quick_metrics_NAME.json``: the metrics without the fields listed in
:data:`IGNORED` (wall times, whether the machine's case cache held the developed state)
and with the step lists sorted (their order is the order in which parallel steps finished;
the names themselves are kept, but for the :data:`TASK_STEPS`). The tests compare a fresh
quick run against these copies (``tests/cases/test_study_blasius.py``,
``tests/cases/test_study_cylinder.py``), so run this after a change that is meant to move
the quick presets' numbers, and commit the result.
"""

from __future__ import annotations

import argparse
import fnmatch
import json
import math
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

# as the tests run (tests/conftest.py): one BLAS thread, whose sums the adaptive loops'
# training amplifies from the last digit to the third; set before numpy is imported
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"

#: Metric fields that differ between runs of the same code, by study, as dotted paths; ``*``
#: stands for any key of a mapping (the name of an adaptive loop, a DRL algorithm).
IGNORED: dict[str, list[str]] = {
    "blasius": ["wall_time_s", "wall_time_this_invocation_s"],
    "cylinder": ["wall_time_s", "wall_time_total_s", "ss_rom.node_epoch_s",
                 "opposition.robust.wall_s", "adaptive.*.wall_s", "drl.*.wall_time",
                 # whether the machine's case cache held the developed state already
                 "developed_state.cached", "developed_state.wall_s"],
}

#: Lists of step names: compared as sets (sorted), since their order is the order in which
#: parallel steps finished.
UNORDERED: dict[str, list[str]] = {
    "blasius": ["steps_computed", "steps_reused"],
    "cylinder": ["steps_computed", "steps_reused"],
}

#: Steps that only hold an executor task's result (an adaptive loop, the CFD-side search, a
#: DRL algorithm: each resumes through stores of its own), left out of the step lists: the
#: work they stand for is in the lists and the metrics either way (shell patterns).
TASK_STEPS: dict[str, list[str]] = {
    "blasius": [],
    "cylinder": ["cfd_reference", "loop_*", "drl_*"],
}


def _drop(obj: Any, path: list[str]) -> None:
    if not isinstance(obj, dict) or not path:
        return
    head, rest = path[0], path[1:]
    keys = list(obj) if head == "*" else [head] if head in obj else []
    for k in keys:
        if rest:
            _drop(obj[k], rest)
        else:
            del obj[k]


def _plain(obj: Any) -> Any:
    # numpy scalars and arrays, as write_json converts them
    return obj.tolist() if hasattr(obj, "tolist") else str(obj)


def _as_written(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _as_written(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_as_written(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return "nan" if math.isnan(obj) else ("inf" if obj > 0 else "-inf")
    return obj


def comparable(study: str, metrics: dict[str, Any]) -> dict[str, Any]:
    """The part of a quick run's metrics that the stored copy holds.

    Parameters
    ----------
    study : {'blasius', 'cylinder'}
        Which study.
    metrics : dict
        Its ``metrics.json`` content.

    Returns
    -------
    dict
        A copy without :data:`IGNORED`, the :data:`UNORDERED` lists sorted and without
        :data:`TASK_STEPS`.
    """
    if study not in IGNORED:
        raise ValueError(f"study must be one of {sorted(IGNORED)}, got {study!r}")
    # as metrics.json holds them: non-finite floats as the strings write_json writes
    out = _as_written(json.loads(json.dumps(metrics, default=_plain)))
    for dotted in IGNORED[study]:
        _drop(out, dotted.split("."))
    for key in UNORDERED[study]:
        if isinstance(out.get(key), list):
            out[key] = sorted(n for n in out[key]
                              if not any(fnmatch.fnmatchcase(n, p) for p in TASK_STEPS[study]))
    return out


def machine() -> str:
    """The arithmetic a quick run's numbers depend on: CPU model and vector units.

    A quick run repeats bit for bit on one machine; another CPU's kernels (numpy's and
    torch's vector width, BLAS blocking) round the same sums differently, and the adaptive
    loops' training and the searches that stop on a budget carry such differences into
    every later digit. The stored copy records where it was made, and a mismatch names it.

    Returns
    -------
    str
        E.g. ``'AMD EPYC; numpy X86_V2 X86_V3 X86_V4; torch AVX512'``.
    """
    import platform

    import numpy as np

    cpu = platform.processor() or platform.machine()
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as fh:
            cpu = next(ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name"))
    except (OSError, StopIteration):
        pass
    try:   # numpy's private table of the CPU features its kernels dispatch on
        feats = np._core._multiarray_umath.__cpu_features__
        simd = " ".join(sorted(k for k, v in feats.items() if v and k.startswith("X86_V")))
    except AttributeError:
        simd = "?"
    try:
        import torch

        cap = torch.backends.cpu.get_cpu_capability()
    except Exception:  # noqa: BLE001 - the fingerprint is informative only
        cap = "?"
    return f"{cpu}; numpy {simd}; torch {cap}"


def write_copy(study: str, metrics: dict[str, Any], data: Path = DATA) -> Path:
    """Write ``quick_metrics_<study>.json`` from a quick run's metrics.

    Parameters
    ----------
    study : {'blasius', 'cylinder'}
        Which study.
    metrics : dict
        Its ``metrics.json`` content.
    data : Path
        Directory of the stored copies.

    Returns
    -------
    Path
        The file written.
    """
    data.mkdir(parents=True, exist_ok=True)
    path = data / f"quick_metrics_{study}.json"
    doc = {"study": study, "preset": "quick", "ignored": IGNORED[study],
           "unordered": UNORDERED[study], "task_steps": TASK_STEPS[study],
           "machine": machine(),
           "metrics": comparable(study, metrics)}
    path.write_text(json.dumps(doc, indent=1, sort_keys=True) + "\n", encoding="utf-8")
    return path


def _run_quick(study: str, out: Path) -> dict[str, Any]:
    # exactly as the tests' quick-preset fixtures run it
    if study == "blasius":
        from flowctl.cases.blasius.study import run_study

        return run_study("quick", out)
    from flowctl.cases.cylinder.study import run_study

    # a fresh cache: the developed state is computed, as in the test's fixture
    os.environ["FLOWCTL_CACHE"] = str(out / "cache")
    return run_study("quick", out / "run")


def main(argv: list[str] | None = None) -> int:
    """Command-line entry (see the module docstring).

    Parameters
    ----------
    argv : list of str, optional
        Arguments (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code.
    """
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--study", choices=["blasius", "cylinder", "all"], default="all")
    ap.add_argument("--from-run", type=Path, default=None, metavar="DIR",
                    help="take DIR/metrics.json of a finished quick run instead of running")
    args = ap.parse_args(argv)
    studies = ["blasius", "cylinder"] if args.study == "all" else [args.study]
    if args.from_run is not None and len(studies) != 1:
        ap.error("--from-run needs --study blasius or --study cylinder")
    for study in studies:
        if args.from_run is not None:
            metrics = json.loads((args.from_run / "metrics.json").read_text())
        else:
            with tempfile.TemporaryDirectory(prefix=f"quick_{study}_") as tmp:
                metrics = _run_quick(study, Path(tmp))
        print(write_copy(study, metrics))
    return 0


if __name__ == "__main__":
    sys.exit(main())
