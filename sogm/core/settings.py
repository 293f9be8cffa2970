"""Settings as files and `--set section.field=value` overrides, for any (nested, frozen) dataclass config.

A settings file is JSON: nested objects for sections, e.g. {"train": {"epochs": 3}, "grid": {"dl": 0.1}}. Only
the fields it names change; the rest keep the base config's values. `--set` values are read as JSON where they
parse (3, 0.5, true, [1, 2], null) and as strings otherwise (--set loss.name=focal).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path
from typing import Any

from sogm.core.errors import SogmError


def parse_sets(pairs: list[str] | None) -> dict:
    """["train.epochs=3", "grid.dl=0.1"] -> {"train": {"epochs": 3}, "grid": {"dl": 0.1}}."""
    tree: dict = {}
    for pair in pairs or ():
        key, sep, text = pair.partition("=")
        if not sep or not key:
            raise SogmError(f"--set wants section.field=value, got {pair!r}")
        try:
            value = json.loads(text)
        except json.JSONDecodeError:
            value = text
        node = tree
        *sections, name = key.split(".")
        for section in sections:
            node = node.setdefault(section, {})
            if not isinstance(node, dict):
                raise SogmError(f"--set {key}: {section!r} is a field, not a section")
        node[name] = value
    return tree


def read_settings(path: str | Path) -> dict:
    path = Path(path)
    if not path.is_file():
        raise SogmError("no such settings file", path)
    try:
        tree = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SogmError(f"not valid JSON: {e}", path) from None
    if not isinstance(tree, dict):
        raise SogmError("a settings file holds one JSON object", path)
    return tree


def merge(base: dict, changes: dict) -> dict:
    """Nested dicts merged, `changes` winning."""
    out = dict(base)
    for key, value in changes.items():
        out[key] = merge(out[key], value) if isinstance(value, dict) and isinstance(out.get(key), dict) else value
    return out


def _as_field(value: Any, current: Any) -> Any:
    # JSON has lists where the frozen dataclasses hold (hashable) tuples
    if isinstance(value, list):
        return tuple(_as_field(v, None) for v in value)
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    return value


def apply_settings(config, changes: dict, where: str | Path | None = None, prefix: str = ""):
    """A copy of the dataclass `config` with `changes` (nested dicts) applied; unknown names are an error."""
    if not changes:
        return config
    fields = {f.name for f in dataclasses.fields(config)}
    unknown = sorted(set(changes) - fields)
    if unknown:
        names = ", ".join(prefix + u for u in unknown)
        raise SogmError(f"unknown setting(s) {names} (have: {', '.join(sorted(prefix + f for f in fields))})", where)
    replaced = {}
    for name, value in changes.items():
        current = getattr(config, name)
        if dataclasses.is_dataclass(current) and isinstance(value, dict):
            replaced[name] = apply_settings(current, value, where, f"{prefix}{name}.")
        else:
            replaced[name] = _as_field(value, current)
    try:
        return dataclasses.replace(config, **replaced)
    except (TypeError, ValueError) as e:
        raise SogmError(f"bad setting: {e}", where) from None


def settings_from_args(config, file: str | Path | None, sets: list[str] | None):
    """The command line's --config FILE then --set overrides, applied to `config`."""
    if file:
        config = apply_settings(config, read_settings(file), file)
    return apply_settings(config, parse_sets(sets), "--set")


def as_settings(config) -> dict:
    """A dataclass config as the nested dict a settings file holds."""
    return dataclasses.asdict(config)
