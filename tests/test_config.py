"""Strict study configuration."""

import pytest

from flowctl.config import load_config

DEFAULTS = {"flow": {"dt": 0.5, "nx": 100, "sensors": [450.0, 550.0]}, "name": "x", "on": True}
RANGES = {"flow.dt": (0.0, 1.0), "flow.sensors": (0.0, 900.0)}


def test_merge_and_types():
    cfg, origin = load_config({"flow": {"dt": 1}}, DEFAULTS, prefix="t", ranges=RANGES)
    assert cfg["flow"]["dt"] == 1.0 and isinstance(cfg["flow"]["dt"], float)
    assert cfg["flow"]["nx"] == 100 and origin == "mapping"
    assert DEFAULTS["flow"]["dt"] == 0.5  # defaults untouched


@pytest.mark.parametrize("over, match", [
    ({"flow": {"dx": 1.0}}, "flow.dx"),
    ({"flow": {"nx": 1.5}}, "flow.nx"),
    ({"flow": {"dt": 2.0}}, "flow.dt"),
    ({"flow": {"sensors": [450.0, 1e4]}}, "flow.sensors"),
    ({"on": 1}, "on"),
    ({"flow": 3}, "flow"),
])
def test_bad_keys_and_values_named(over, match):
    with pytest.raises(ValueError, match=match):
        load_config(over, DEFAULTS, prefix="t", ranges=RANGES)


def test_toml_file(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('name = "y"\n[flow]\nnx = 7\n')
    cfg, origin = load_config(p, DEFAULTS, prefix="t")
    assert cfg["name"] == "y" and cfg["flow"]["nx"] == 7 and origin == str(p)


def test_unknown_preset():
    with pytest.raises(ValueError, match="preset"):
        load_config("no-such-preset", DEFAULTS, prefix="t")


def test_dump_toml_round_trips():
    import tomllib

    from flowctl.config import dump_toml

    cfg = {"a": {"x": 1, "y": 1e-06, "s": 'q"\\b', "l": [1.0, 2], "b": True},
           "b": {"z": -0.5}}
    text = dump_toml(cfg, header="used by a test")
    assert text.startswith("# used by a test")
    assert tomllib.loads(text) == cfg
