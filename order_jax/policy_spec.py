"""A saved policy's spec, read back: the public helpers every policy kind's builder uses, and
the registry of kinds.

A kind is a name in spec["kind"] with a builder `builder(spec, where) -> Policy` that reads
spec["configs"] and raises PolicyFileError (naming `where` and the field) on a bad spec.
Kinds register themselves where their policies are defined: "raw" and "order" in
order_jax.policies, the baselines' in order_jax.baselines (registered when that package is
imported: the entry points import it). This module imports nothing of the package, so any
module may use it without an import cycle.

  PolicyFileError                        a policy folder is missing, corrupt, or does not fit
  config_from_json(cls, fields, where)   a frozen config dataclass from JSON (lists -> tuples)
  config_dict(cfg)                       a config dataclass as JSON-ready fields
  spec_configs(spec, where, names)       spec["configs"], checked to hold `names`
  register_kind(kind, builder) ; builder_for(kind) -> builder or None ; kinds() -> sorted names
"""

from __future__ import annotations

import dataclasses
from typing import Any, Callable


class PolicyFileError(ValueError):
    """A policy folder is missing, corrupt, or does not fit the requested env/config."""


def config_from_json(cls, fields: Any, where: str):
    """Rebuilds a frozen config dataclass from JSON; lists become tuples (hashable)."""
    if not isinstance(fields, dict):
        raise PolicyFileError(f"{where}: expected an object of {cls.__name__} fields, got {type(fields).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(fields) - known)
    if unknown:
        raise PolicyFileError(f"{where}: unknown {cls.__name__} field(s) {unknown}; expected some of {sorted(known)}")
    clean = {k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()}
    try:
        return cls(**clean)
    except (TypeError, ValueError) as e:
        raise PolicyFileError(f"{where}: invalid {cls.__name__}: {e}") from None


def config_dict(cfg) -> dict:
    """A config dataclass as JSON-ready fields (for spec["configs"])."""
    return {k: list(v) if isinstance(v, tuple) else v for k, v in dataclasses.asdict(cfg).items()}


def spec_configs(spec: dict, where: str, names: tuple) -> dict:
    """spec["configs"], refused unless it is an object holding every one of `names`."""
    configs = spec.get("configs")
    if not isinstance(configs, dict):
        raise PolicyFileError(f"{where}: field 'configs' must be an object with {list(names)}")
    missing = [n for n in names if n not in configs]
    if missing:
        raise PolicyFileError(f"{where}: field 'configs' lacks {missing}")
    return configs


def spec_config(spec: dict, where: str, cls, name: str, names: tuple):
    """configs[name] of a spec whose configs must hold `names`, as a `cls` instance."""
    return config_from_json(cls, spec_configs(spec, where, names)[name], f"{where}: configs.{name}")


_KINDS: dict[str, Callable] = {}


def register_kind(kind: str, builder: Callable) -> None:
    """Adds (or replaces) a policy kind: builder(spec, where) -> Policy."""
    _KINDS[kind] = builder


def builder_for(kind: str) -> Callable | None:
    """The registered builder of `kind`, or None."""
    return _KINDS.get(kind)


def kinds() -> list[str]:
    """The registered kinds, sorted."""
    return sorted(_KINDS)
