"""The DRL study end to end on its quick preset, its resume by episode, and its config checks."""

from __future__ import annotations

import json

import numpy as np
import pytest

pytest.importorskip("stable_baselines3")

from flowctl.cases.drl import load_study_config, run_study  # noqa: E402
from flowctl.cli import main  # noqa: E402
from flowctl.config import Overrides  # noqa: E402


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("drl_quick")
    assert main(["study", "drl", "--config", "quick", "--out", str(out)]) == 0
    return out, json.loads((out / "metrics.json").read_text())


@pytest.mark.slow
def test_quick_preset_writes_the_report(quick_run):
    out, m = quick_run
    for f in ("report.md", "report.html", "metrics.json", "config.toml",
              "figures/sample_efficiency.png", "figures/sample_efficiency.pdf",
              "figures/learning_curves.png", "figures/learning_curves.pdf",
              "tables/sample_efficiency.md", "tables/sample_efficiency.csv",
              "tables/ours_vs_sb3.md", "tables/speed.md"):
        assert (out / f).is_file(), f
    # 2 algorithms x 2 implementations x 2 rewards x 1 seed
    assert len(m["runs"]) == 8
    assert {r["method"] for r in m["sample_efficiency"]} == {
        f"{a} ({i}), reward {r}" for a in ("TD3", "SAC") for i in ("ours", "SB3")
        for r in ("performance", "sensors")}
    for row in m["sample_efficiency"]:
        assert {"cfd_units_to_2pct", "cfd_units_to_4pct"} <= set(row)
    # bookkeeping: 8 runs x 2 episodes x 20 control periods of 0.1 D/U, no lead-in
    assert m["training_cfd_units"] == pytest.approx(8 * 2 * 20 * 0.1)
    for run in m["runs"].values():
        assert len(run["returns"]) == 2
        assert run["curve"]["units"] == pytest.approx([2.0, 4.0])
    assert {r["implementation"] for r in m["speed"]} == {"ours", "SB3"}
    assert "Sample efficiency" in (out / "report.md").read_text()


@pytest.mark.slow
def test_resume_by_episode_gives_the_uninterrupted_numbers(quick_run, tmp_path):
    _, full = quick_run
    # a study stopped after its first episode, then resumed to the preset's two
    run_study(Overrides("quick", {"training": {"episodes": 1}}), out=tmp_path)
    m = run_study("quick", out=tmp_path, resume=True)
    assert all(s.endswith("_ep0002") for s in m["steps_computed"])
    assert sum(s.endswith("_ep0001") for s in m["steps_reused"]) == 8
    for tag, run in full["runs"].items():
        assert m["runs"][tag]["returns"] == run["returns"], tag
        assert ([e["drag_reduction"] for e in m["runs"][tag]["evaluations"]]
                == [e["drag_reduction"] for e in run["evaluations"]]), tag


@pytest.mark.slow
def test_report_reads_a_cylinder_run(quick_run, cylinder_quick_run, tmp_path):
    # [compare] only changes the report: the resumed study reuses every step and adds the
    # cylinder study's adaptive loops and CFD-side searches to the table and the figure
    import shutil

    out, full = quick_run
    cyl_dir, cyl_metrics, _ = cylinder_quick_run
    work = tmp_path / "drl"
    shutil.copytree(out, work)
    m = run_study(Overrides("quick", {"compare": {"cylinder_run": str(cyl_dir)}}), out=work,
                  resume=True)
    assert m["steps_computed"] == []
    rows = {r["method"]: r for r in m["sample_efficiency"]}
    cylinder_rows = set(cyl_metrics["adaptive"]) | {
        k for k in cyl_metrics["methods"] if "CFD search" in k}
    assert set(rows) == {r["method"] for r in full["sample_efficiency"]} | cylinder_rows
    best = max(v["best_drag_reduction"] for v in cyl_metrics["adaptive"].values())
    assert m["adaptive_best_drag_reduction"] == best
    for row in rows.values():
        assert {"cfd_units_to_2pct", "cfd_units_to_4pct", "cfd_units_to_adaptive_best",
                "cfd_units_to_best_drl"} <= set(row)
    ratio = m["sample_efficiency_ratio"]
    top = max(m["methods"], key=lambda k: np.median(m["methods"][k]["final_best"]))
    assert ratio["best_drl_method"] == top
    assert ratio["best_drl_drag_reduction"] == pytest.approx(
        np.median(m["methods"][top]["final_best"]))
    for tag, run in full["runs"].items():
        assert m["runs"][tag]["returns"] == run["returns"], tag
    text = (work / "report.md").read_text()
    assert "the adaptive loop's best" in text and str(cyl_dir) in text


@pytest.mark.parametrize("over,match", [
    ({"training": {"algorithms": ["ddpg"]}}, "training.algorithms"),
    ({"training": {"rewards": ["sensors", "sensors"]}}, "training.rewards"),
    ({"training": {"seeds": []}}, "training.seeds"),
    ({"evaluation": {"t0": 5.0, "duration": 4.0}}, "evaluation.t0"),
    ({"training": {"episodes": 0}}, "training.episodes"),
    ({"td3": {"lr": float("nan")}}, "td3.lr"),
    ({"compare": {"cylinder_run": "/nonexistent/run"}}, "compare.cylinder_run"),
])
def test_bad_config_is_rejected_naming_the_key(over, match):
    with pytest.raises(ValueError, match=match.replace(".", r"\.")):
        load_study_config(Overrides("quick", over))


def test_presets_hold_the_paper_budget():
    cfg, _, case = load_study_config("default")
    tr = cfg["training"]
    assert tr["episodes"] >= 100 and len(tr["seeds"]) >= 3
    assert set(tr["algorithms"]) == {"td3", "sac"}
    assert set(tr["rewards"]) == {"performance", "sensors"}
    assert set(tr["implementations"]) == {"flowctl", "sb3"}
    assert tr["episode_duration"] == 45.0
    # the paper's table (appendix): learning rates, buffer, network, batch, noise, entropy
    assert (cfg["td3"]["lr"], cfg["sac"]["lr"]) == (1e-4, 3e-4)
    for a in ("td3", "sac"):
        assert cfg[a]["hidden"] == [128, 128] and cfg[a]["batch_size"] == 256
        assert cfg[a]["buffer_size"] == 10**6 and cfg[a]["gamma"] == 0.99
    assert (cfg["td3"]["exploration_noise"], cfg["td3"]["noise_decay"]) == (0.15, 0.998)
    assert cfg["sac"]["target_entropy"] == -1.0
    # no --config is the default preset
    assert load_study_config(None)[0] == cfg
    full, _, case_full = load_study_config("full")
    assert full["training"] == tr and case_full.h_body < case.h_body
