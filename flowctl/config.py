"""Study configuration: TOML files or shipped presets merged strictly over defaults.

Every study defines a nested ``defaults`` dict (which fixes the allowed keys and their
types) and a ``ranges`` dict of dotted keys to ``(low, high)`` bounds. A user file may set
any subset of the keys; an unknown key, a value of the wrong type or a value out of range
is rejected with a ``ValueError`` naming the dotted key *before* anything runs.
"""

from __future__ import annotations

import copy
import importlib.resources
import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


def preset_names(prefix: str) -> list[str]:
    """List the shipped presets whose file name starts with ``prefix + '_'``.

    Parameters
    ----------
    prefix : str
        Study name, e.g. ``'blasius'``.

    Returns
    -------
    list of str
        Preset names (file stems without the prefix).
    """
    files = importlib.resources.files("flowctl.presets")
    names = []
    for entry in files.iterdir():
        name = entry.name
        if name.startswith(prefix + "_") and name.endswith(".toml"):
            names.append(name[len(prefix) + 1 : -5])
    return sorted(names)


def read_toml(source: str | Path, *, prefix: str) -> tuple[dict[str, Any], str]:
    """Read a TOML file, or the shipped preset ``<prefix>_<source>.toml``.

    Parameters
    ----------
    source : str or path
        A path to a ``.toml`` file, or a preset name such as ``'quick'``.
    prefix : str
        Study name used to find presets.

    Returns
    -------
    data : dict
        The parsed TOML.
    origin : str
        ``'preset:<name>'`` or the file path.
    """
    path = Path(str(source))
    if path.suffix == ".toml" or path.exists():
        if not path.is_file():
            raise ValueError(f"config file {str(path)!r} does not exist")
        with open(path, "rb") as fh:
            return tomllib.load(fh), str(path)
    names = preset_names(prefix)
    if str(source) not in names:
        raise ValueError(f"config {str(source)!r} is neither a TOML file nor a preset; "
                         f"presets for {prefix!r}: {names}")
    res = importlib.resources.files("flowctl.presets").joinpath(f"{prefix}_{source}.toml")
    return tomllib.loads(res.read_text()), f"preset:{source}"


def _merge(base: dict[str, Any], over: Mapping[str, Any], path: str) -> None:
    for key, value in over.items():
        dotted = f"{path}.{key}" if path else str(key)
        if key not in base:
            raise ValueError(f"unknown config key {dotted!r}; allowed here: {sorted(base)}")
        ref = base[key]
        if isinstance(ref, dict):
            if not isinstance(value, Mapping):
                raise ValueError(f"config key {dotted!r} must be a table")
            _merge(ref, value, dotted)
            continue
        base[key] = _coerce(value, ref, dotted)


def _coerce(value: Any, ref: Any, dotted: str) -> Any:
    if isinstance(ref, bool):
        if not isinstance(value, bool):
            raise ValueError(f"config key {dotted!r} must be true/false, got {value!r}")
        return value
    if isinstance(ref, int) and not isinstance(ref, bool):
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"config key {dotted!r} must be an integer, got {value!r}")
        return value
    if isinstance(ref, float):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"config key {dotted!r} must be a number, got {value!r}")
        return float(value)
    if isinstance(ref, str):
        if not isinstance(value, str):
            raise ValueError(f"config key {dotted!r} must be a string, got {value!r}")
        return value
    if isinstance(ref, list):
        if not isinstance(value, list):
            raise ValueError(f"config key {dotted!r} must be a list, got {value!r}")
        if ref:
            return [_coerce(v, ref[0], f"{dotted}[{i}]") for i, v in enumerate(value)]
        return value
    return value


def _get(cfg: Mapping[str, Any], dotted: str) -> Any:
    node: Any = cfg
    for part in dotted.split("."):
        node = node[part]
    return node


def load_config(source: str | Path | Mapping[str, Any] | None, defaults: Mapping[str, Any], *,
                prefix: str, ranges: Mapping[str, tuple[float | None, float | None]] | None = None
                ) -> tuple[dict[str, Any], str]:
    """Merge a user configuration strictly over ``defaults`` and check value ranges.

    Parameters
    ----------
    source : None, str, path or mapping
        None (defaults), a TOML path, a preset name, or an already-parsed mapping.
    defaults : mapping
        Nested defaults; they define the allowed keys and types.
    prefix : str
        Study name used to find presets (``flowctl/presets/<prefix>_<name>.toml``).
    ranges : mapping of str to (low, high), optional
        Inclusive bounds by dotted key (``None`` for an open side). For list values every
        element is checked.

    Returns
    -------
    config : dict
        The merged configuration.
    origin : str
        Where it came from (``'defaults'``, ``'preset:NAME'``, a path or ``'mapping'``).
    """
    cfg = copy.deepcopy(dict(defaults))
    if source is None:
        origin = "defaults"
    elif isinstance(source, Mapping):
        _merge(cfg, source, "")
        origin = "mapping"
    else:
        data, origin = read_toml(source, prefix=prefix)
        _merge(cfg, data, "")
    for dotted, (low, high) in (ranges or {}).items():
        value = _get(cfg, dotted)
        for v in value if isinstance(value, list) else [value]:
            if (low is not None and v < low) or (high is not None and v > high):
                raise ValueError(f"config key {dotted!r} = {v!r} is out of range "
                                 f"[{low}, {high}]")
    return cfg, origin


def dump_toml(cfg: Mapping[str, Mapping[str, Any]], *, header: str = "") -> str:
    """Write a two-level configuration (tables of scalars and lists) as TOML text.

    The inverse of :func:`read_toml` for the studies' configurations, used to record the
    configuration a run actually used.

    Parameters
    ----------
    cfg : mapping of str to mapping
        ``{section: {key: value}}`` with bool, int, float, str or list values.
    header : str, optional
        A comment line written first (without the ``#``).

    Returns
    -------
    str
        TOML text, one ``[section]`` per table.
    """
    def val(v: Any) -> str:
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, str):
            return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(val(x) for x in v) + "]"
        if isinstance(v, float):
            return repr(v)
        return str(v)

    lines = [f"# {header}", ""] if header else []
    for section, table in cfg.items():
        lines.append(f"[{section}]")
        for k, v in table.items():
            lines.append(f"{k} = {val(v)}")
        lines.append("")
    return "\n".join(lines)
