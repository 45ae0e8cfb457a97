"""The config's text forms: ``override`` sets fields from ``section.field=value`` assignments (train.py's
``--set``), and ``to_dict``/``from_dict`` give the JSON written into checkpoints and exported policies."""
from __future__ import annotations

import dataclasses
from typing import Any

from efn_jax.config.learners import NO_RETRIEVAL
from efn_jax.config.sections import DERIVED, REFERENCE_GAIN, EFNConfig
from efn_jax.errors import UsageError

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
    """``override(cfg, ["sac.batch_size=128", "network.residual_bound=0.2"])``: set fields by dotted name,
    each value parsed as the field's type. Unknown sections or fields raise a ValueError naming them; a field a run
    derives (``DERIVED``) a UsageError naming the setting it is derived from."""
    sections: dict[str, dict] = {}
    for item in assignments:
        name, sep, text = item.partition("=")
        name = name.strip()
        section, dot, field = name.partition(".")
        if not sep or not dot:
            raise ValueError(f"expected section.field=value, got {item!r}")
        if name in DERIVED:
            raise UsageError(f"{name} is derived from {DERIVED[name]} when a run starts and cannot be set; set "
                             f"{DERIVED[name]} instead")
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
        if key == "network" and "residual_bound" not in section and "residual_scale" in section:
            section = _bound_of_old_pair(section, bool(data.get("method", {}).get("direct_action", False)))
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(section) - known
        if unknown:
            raise ValueError(f"config section {key!r} has unknown fields {sorted(unknown)}")
        kwargs[key] = cls(**section)
    unknown_sections = set(data) - set(SECTIONS) - {"name"}
    if unknown_sections:
        raise ValueError(f"config has unknown sections {sorted(unknown_sections)}")
    return EFNConfig(**kwargs)



def _bound_of_old_pair(network: dict, direct_action: bool) -> dict:
    """A network section saved with the residual as two fields (``residual_control``, the bound in control units or
    None, and ``residual_scale``, the latent scale that ran) as one bound beside its derived scale: the bound, or
    where there was none the latent scale at its decoder gain (1 with ``direct_action``, else ``REFERENCE_GAIN``)."""
    network = dict(network)
    bound = network.pop("residual_control", None)
    if bound is None:
        bound = network["residual_scale"] * (1.0 if direct_action else REFERENCE_GAIN)
    return dict(network, residual_bound=bound)
