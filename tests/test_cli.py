"""The command line: flags, and every user error as one line on stderr before anything is
written."""

import socket
import subprocess
import sys

import pytest

from flowctl import cli
from flowctl.cases.blasius import study as blasius_study
from flowctl.cases.cylinder import study as cylinder_study
from flowctl.executor import ExecutorError


@pytest.fixture
def no_run(monkeypatch):
    """Replace the studies' run_study: record the configuration each would run with."""
    seen = []

    def fake(load):
        def run_study(config, out, resume):
            seen.append((load(config), out, resume))
            return {"wall_time_s": 1.0, "flow_time_units": 2.0}
        return run_study

    monkeypatch.setattr(blasius_study, "run_study", fake(blasius_study.load_study_config))
    monkeypatch.setattr(cylinder_study, "run_study", fake(cylinder_study.load_study_config))
    return seen


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cases(tmp):
    """(argv, text the one line must contain); the run directory is tmp/run."""
    out = str(tmp / "run")
    (tmp / "bad.toml").write_text("[era]\nstride = -3\n")
    (tmp / "nan.toml").write_text("[timeline]\namplitude = nan\n")
    (tmp / "str.toml").write_text('[era]\nn_states = "60"\n')
    (tmp / "key.toml").write_text("[era]\nn_statez = 60\n")
    (tmp / "exec.toml").write_text('[run]\nexecutor = "slurm"\n')
    (tmp / "syntax.toml").write_text("[era\n")
    (tmp / "afile").write_text("x")
    port = _free_port()
    base = ["study", "blasius", "--out", out]
    return [
        (base + ["--config", str(tmp / "bad.toml")], "era.stride"),
        (base + ["--config", str(tmp / "nan.toml")], "timeline.amplitude"),
        (base + ["--config", str(tmp / "str.toml")], "era.n_states"),
        (base + ["--config", str(tmp / "key.toml")], "era.n_statez"),
        (base + ["--config", str(tmp / "exec.toml")], "run.executor"),
        (base + ["--config", str(tmp / "syntax.toml")], "syntax.toml"),
        (base + ["--config", str(tmp / "missing.toml")], "does not exist"),
        (base + ["--config", "no-such-preset"], "preset"),
        (["study", "blasius", "--out", str(tmp / "afile")], "not a directory"),
        (["study", "blasius", "--out", str(tmp / "afile" / "run")], "is a file"),
        (base + ["--workers", "0"], "--workers"),
        (base + ["--workers", "two"], "--workers"),
        (base + ["--workers", "65"], "run.workers"),
        (base + ["--executor", "slurm"], "--executor"),
        (base + ["--scheduler", "tcp://10.0.0.5"], "--scheduler"),
        (base + ["--scheduler", "http://10.0.0.5:8786"], "--scheduler"),
        (base + ["--executor", "local", "--scheduler", "tcp://10.0.0.5:8786"], "--scheduler"),
        (base + ["--scheduler", f"tcp://127.0.0.1:{port}"], "cannot reach"),
        (["study", "pipe", "--out", out], "pipe"),
        (["study", "blasius", "--out", out, "--bogus"], "--bogus"),
        (["study", "cylinder", "--out", out, "--workers", "65"], "run.workers"),
        (base + ["--set", "era.stride"], "--set"),
        (base + ["--set", "stride=3"], "--set"),
        (base + ["--set", "era..stride=3"], "--set"),
        (base + ["--set", "era.stride=-3"], "era.stride"),
        (base + ["--set", "era.stride=nan"], "era.stride"),
        (base + ["--set", "era.stridez=3"], "era.stridez"),
        (base + ["--set", "era.stride=3", "--set", "era.stride=4"], "given twice"),
        (base + ["--set", "era.n_states=sixty"], "era.n_states"),
        ([], "command"),
    ]


def test_every_user_error_is_one_line_before_anything_is_written(tmp_path, capsys, no_run):
    for argv, text in _cases(tmp_path):
        code = cli.main(argv)
        err = capsys.readouterr().err
        lines = err.strip().splitlines()
        assert code == 2, (argv, code, err)
        assert len(lines) == 1 and text in lines[0], (argv, err)
        assert not (tmp_path / "run").exists(), argv
    assert no_run == []


def test_flags_override_the_run_table(tmp_path, capsys, no_run):
    with socket.socket() as srv:   # something listens there: the address is reachable
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        addr = f"tcp://127.0.0.1:{srv.getsockname()[1]}"
        assert cli.main(["study", "blasius", "--config", "quick", "--out",
                         str(tmp_path / "a"), "--executor", "dask", "--scheduler", addr,
                         "--workers", "3", "--resume"]) == 0
    (cfg, origin, _), out, resume = no_run[-1]
    assert cfg["run"]["executor"] == "dask" and cfg["run"]["scheduler"] == addr
    assert cfg["run"]["workers"] == 3 and out == str(tmp_path / "a") and resume is True
    assert origin.startswith("preset:quick + command line (") and "run.workers=3" in origin
    assert cfg["era"]["n_states"] == 60   # the preset is still there
    assert "report:" in capsys.readouterr().out
    # --scheduler alone implies dask; no flag leaves the configuration's [run] as it is
    assert cli.main(["study", "cylinder", "--out", str(tmp_path / "b"),
                     "--scheduler", ""]) == 0
    assert no_run[-1][0][0]["run"]["executor"] == "dask"
    # the cylinder's independent loops and runs are executor tasks too
    assert cli.main(["study", "cylinder", "--out", str(tmp_path / "d"), "--workers", "2"]) == 0
    assert no_run[-1][0][0]["run"]["workers"] == 2
    assert cli.main(["study", "blasius", "--out", str(tmp_path / "c")]) == 0
    cfg = no_run[-1][0][0]
    assert cfg["run"]["executor"] == "local" and cfg["run"]["workers"] == 2


def test_set_changes_any_key_as_a_file_would(tmp_path, capsys, no_run):
    # TOML values (number, list, boolean), bare text, and the [run] flags beside --set
    assert cli.main(["study", "blasius", "--config", "quick", "--out", str(tmp_path / "a"),
                     "--set", "era.stride=7", "--set", "baseline.orders=[0, 1]",
                     "--set", "sensor.enabled=false", "--set", "run.workers=3",
                     "--workers", "1"]) == 0
    (cfg, origin, _), _, _ = no_run[-1]
    assert cfg["era"]["stride"] == 7 and cfg["baseline"]["orders"] == [0, 1]
    assert cfg["sensor"]["enabled"] is False
    assert cfg["run"]["workers"] == 1           # the flag wins over --set run.workers
    assert cfg["era"]["n_states"] == 60         # the rest of the preset is still there
    assert "era.stride=7" in origin
    assert cli.main(["study", "cylinder", "--config", "quick", "--out", str(tmp_path / "b"),
                     "--set", "flow.cache_dir=some/dir"]) == 0
    assert no_run[-1][0][0]["flow"]["cache_dir"] == "some/dir"


@pytest.mark.parametrize("exc, code, text", [
    (ExecutorError("lost the Dask scheduler at tcp://x:1; rerun with --resume"), 3, "lost"),
    (KeyboardInterrupt(), 130, "--resume"),
])
def test_failures_during_the_run_are_one_line(tmp_path, capsys, monkeypatch, exc, code, text):
    def run_study(config, out, resume):
        raise exc

    monkeypatch.setattr(blasius_study, "run_study", run_study)
    assert cli.main(["study", "blasius", "--out", str(tmp_path / "r")]) == code
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and text in lines[0]


def test_console_entry_prints_one_line(tmp_path):
    # the real process: nothing else (warnings, tracebacks) reaches stderr
    res = subprocess.run([sys.executable, "-m", "flowctl", "study", "blasius", "--out",
                          str(tmp_path / "run"), "--workers", "0"], capture_output=True,
                         text=True, timeout=120)
    assert res.returncode == 2 and res.stdout == ""
    assert res.stderr.count("\n") == 1 and "--workers" in res.stderr
    assert not (tmp_path / "run").exists()
    res = subprocess.run([sys.executable, "-m", "flowctl", "study", "--help"],
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and "--scheduler" in res.stdout and "--executor" in res.stdout


def _numbers(obj, path=""):
    """Flatten metrics.json to {path: value}, leaving out wall times, the origin string and
    the order of the step lists (computed in whatever order the workers finished)."""
    out = {}
    if isinstance(obj, dict):
        for k, v in obj.items():
            if "wall" in k or k == "config_origin":
                continue
            if k.startswith("steps_"):
                out[f"{path}.{k}"] = sorted(v)
                continue
            out.update(_numbers(v, f"{path}.{k}"))
    elif isinstance(obj, list) and any(isinstance(v, (dict, list)) for v in obj):
        for i, v in enumerate(obj):
            out.update(_numbers(v, f"{path}[{i}]"))
    else:
        out[path] = obj
    return out


@pytest.mark.slow
def test_quick_preset_on_dask_writes_the_local_metrics(tmp_path):
    """``flowctl study blasius --config quick`` with ``--executor dask`` (a 2-worker
    LocalCluster) writes the metrics.json of the local run, every number to the last digit."""
    import json

    base = ["study", "blasius", "--config", "quick", "--workers", "2"]
    assert cli.main(base + ["--out", str(tmp_path / "local"), "--executor", "local"]) == 0
    assert cli.main(base + ["--out", str(tmp_path / "dask"), "--executor", "dask"]) == 0
    local = json.loads((tmp_path / "local" / "metrics.json").read_text())
    dask = json.loads((tmp_path / "dask" / "metrics.json").read_text())
    a, b = _numbers(local), _numbers(dask)
    assert len(a) > 100 and a.keys() == b.keys()
    assert {k for k in a if a[k] != b[k]} == set()
    assert dask["config_origin"].startswith("preset:quick + command line (run.executor=dask")
