"""Test configuration: headless plots, one thread per library, deterministic seeds."""

import os

os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng():
    """A seeded numpy Generator."""
    return np.random.default_rng(12345)


def _load_tool(name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "tools" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_tools_{name}", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _differences(stored, fresh, where, out, rtol):
    if isinstance(stored, dict) and isinstance(fresh, dict):
        for k in sorted(set(stored) | set(fresh)):
            if k not in stored or k not in fresh:
                out.append(f"{where}.{k}: only in the {'fresh run' if k in fresh else 'copy'}")
            else:
                _differences(stored[k], fresh[k], f"{where}.{k}", out, rtol)
    elif isinstance(stored, list) and isinstance(fresh, list):
        if len(stored) != len(fresh):
            out.append(f"{where}: {len(stored)} items stored, {len(fresh)} now")
        for i, (a, b) in enumerate(zip(stored, fresh)):
            _differences(a, b, f"{where}[{i}]", out, rtol)
    elif (isinstance(stored, float) and isinstance(fresh, float)
          and not isinstance(stored, bool)):
        if not (stored == fresh or abs(stored - fresh) <= rtol * max(abs(stored), abs(fresh))):
            out.append(f"{where}: stored {stored!r}, now {fresh!r}")
    elif stored != fresh or type(stored) is not type(fresh):
        out.append(f"{where}: stored {stored!r}, now {fresh!r}")


@pytest.fixture(scope="session")
def stored_quick_metrics():
    """``check(study, metrics)``: a quick run's metrics against ``tests/data/``'s copy.

    Every field but those the copy lists as ignored (wall times, cache paths) must agree:
    integers, strings, flags and list lengths exactly, floats to 1e-9 relative (one machine
    repeats a quick run bit for bit; the margin covers sums re-ordered by a thread count).
    Another kind of CPU rounds differently, and the adaptive loops' training and the
    searches cut off by a budget carry that into later digits: the copy records the machine
    it was made on (``tools/update_quick_metrics.py``'s ``machine``), and a mismatch names
    both. Regenerate the copies with ``tools/update_quick_metrics.py``.
    """
    import json
    from pathlib import Path

    tool = _load_tool("update_quick_metrics")

    def check(study, metrics):
        path = Path(__file__).resolve().parent / "data" / f"quick_metrics_{study}.json"
        doc = json.loads(path.read_text(encoding="utf-8"))
        assert doc["ignored"] == tool.IGNORED[study], "stored copy from another field list"
        out = []
        _differences(doc["metrics"], tool.comparable(study, metrics), study, out, 1e-9)
        here = tool.machine()
        where = ("" if doc.get("machine") == here else
                 f" [copy made on {doc.get('machine', 'an unrecorded machine')}, this is "
                 f"{here}: another CPU's rounding moves the loops' training and the cut-off "
                 "searches]")
        assert not out, ("the quick preset's metrics moved from tests/data (regenerate with "
                         f"tools/update_quick_metrics.py if that is intended){where}:\n"
                         + "\n".join(out[:40]))

    return check
