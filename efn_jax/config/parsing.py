"""The config's text forms: ``override`` sets fields from ``section.field=value`` assignments (train.py's
``--set``), and ``to_dict``/``from_dict`` give the JSON written into checkpoints and exported policies."""
from __future__ import annotations

import dataclasses
from typing import Any

from efn_jax.config.learners import NO_RETRIEVAL
from efn_jax.config.sections import EFNConfig

# Each section's name in EFNConfig and its dataclass, in EFNConfig's order
SECTIONS = {f.name: type(f.default) for f in dataclasses.fields(EFNConfig) if f.name != "name"}


def _parse_field(text: str, current: Any, name: str):
    if text.lower() == "none":
        return None
    kind = type(current)
    if kind is tuple:  # a comma list of integers
        try:
            return tuple(int(x) for x in text.split(",") if x.strip())
        except ValueError:
            raise ValueError(f"{name} takes a comma list of integers, got {text!r}") from None
    if kind is bool:
        if text.lower() not in ("true", "false", "1", "0"):
            raise ValueError(f"{name} takes true or false, got {text!r}")
        return text.lower() in ("true", "1")
    if kind in (int, float):
        try:
            return kind(text)
        except ValueError:
            raise ValueError(f"{name} takes {'an integer' if kind is int else 'a number'}, got {text!r}") from None
    if current is None:  # an optional number that is unset by default
        try:
            return float(text)
        except ValueError:
            return text
    return text


def override(config: EFNConfig, assignments) -> EFNConfig:
    """``override(cfg, ["sac.batch_size=128", "network.residual_scale=0.2"])``: set fields by dotted name,
    each value parsed as the field's type. Unknown sections or fields raise a ValueError naming them. A residual
    scale given in latent units turns off its derivation from ``residual_control`` (unless that is set too)."""
    sections: dict[str, dict] = {}
    names = [item.partition("=")[0].strip() for item in assignments]
    if "network.residual_scale" in names and "network.residual_control" not in names:
        sections["network"] = {"residual_control": None}
    for item in assignments:
        name, sep, text = item.partition("=")
        section, dot, field = name.strip().partition(".")
        if not sep or not dot:
            raise ValueError(f"expected section.field=value, got {item!r}")
        if section not in SECTIONS:
            raise ValueError(f"unknown config section {section!r}; valid: {', '.join(SECTIONS)}")
        fields = {f.name for f in dataclasses.fields(SECTIONS[section])}
        if field not in fields:
            raise ValueError(f"unknown field {field!r} of section {section!r}; valid: {', '.join(sorted(fields))}")
        current = getattr(getattr(config, section), field)
        sections.setdefault(section, {})[field] = _parse_field(text.strip(), current, name)
    return config.replace(**sections)


def to_dict(config: EFNConfig) -> dict[str, Any]:
    return dataclasses.asdict(config)


def from_dict(data: dict[str, Any]) -> EFNConfig:
    """Inverse of ``to_dict``; unknown keys raise so that a config from another version is not half-read."""
    kwargs: dict[str, Any] = {"name": data.get("name", "default")}
    for key, cls in SECTIONS.items():
        section = dict(data.get(key, {}))
        if key == "method" and "use_retrieval" in section:  # configs written before ``learner`` existed
            if not section.pop("use_retrieval"):
                section.setdefault("learner", NO_RETRIEVAL)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(section) - known
        if unknown:
            raise ValueError(f"config section {key!r} has unknown fields {sorted(unknown)}")
        kwargs[key] = cls(**section)
    unknown_sections = set(data) - set(SECTIONS) - {"name"}
    if unknown_sections:
        raise ValueError(f"config has unknown sections {sorted(unknown_sections)}")
    return EFNConfig(**kwargs)

