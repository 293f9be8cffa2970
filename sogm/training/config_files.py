"""A run's SOGMConfig from a settings file and `--set section.field=value` overrides (sogm.core.settings).

Two kinds of file load:
- a preset with changes, e.g. {"preset": "small", "train": {"epochs": 3}}: the preset it names (without a
  "preset" key: the default preset, the command line's --preset) with only the fields it lists changed;
- a whole config whose "preset" names no preset (a run's config.json, e.g. "preset": "custom"): read by
  SOGMConfig.from_dict as it stands, so a run's config rebuilds that run's network. It names every section.
A whole config of a preset (configs/small.json, configs/paper.json) is both, and loads the same either way.
"""

from __future__ import annotations

from pathlib import Path

from sogm.core.errors import SogmError
from sogm.core.settings import apply_settings, parse_sets, read_settings
from sogm.model.config import PRESETS, SOGMConfig, preset

SECTIONS = ("grid", "backbone", "net2d", "loss", "train")


def load_config(path: str | Path, default_preset: str = "small") -> SOGMConfig:
    """The config a settings file describes (see the module docstring); bad names raise a SogmError naming the
    file and the name."""
    tree = read_settings(path)
    name = tree.get("preset", default_preset)
    if name in PRESETS:
        changes = {k: v for k, v in tree.items() if k != "preset"}
        return apply_settings(preset(name), changes, path)
    missing = [s for s in SECTIONS if s not in tree]
    if missing:
        raise SogmError(f"unknown preset {name!r} (have: {', '.join(PRESETS)}); a file with a preset of its own is "
                        f"a whole config, and this one has no section(s) {', '.join(missing)}", path)
    return SOGMConfig.from_dict(tree, path)


def apply_sets(config: SOGMConfig, sets: list[str] | None) -> SOGMConfig:
    """`--set section.field=value` overrides (values read as JSON where they parse) applied to `config`."""
    return apply_settings(config, parse_sets(sets), "--set")
