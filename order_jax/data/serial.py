"""(De)serialisation shared by the behaviour trainers (brax PPO in collect.py, SAC in sac.py):
the JSON round trip of their frozen settings dataclasses (`hidden` is a tuple in Python, a
list in JSON) and a shape-checked flax msgpack restore of network parameters."""

from __future__ import annotations

import dataclasses

import numpy as np


class JSONSettings:
    """Mixin for a frozen dataclass with a `hidden: tuple[int, ...]` field."""

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d["hidden"] = list(self.hidden)
        return d

    @classmethod
    def from_dict(cls, d: dict):
        d = dict(d)
        d["hidden"] = tuple(d["hidden"])
        return cls(**d)


def restore_like(template, data: bytes):
    """flax msgpack bytes -> a pytree shaped like `template`; ValueError when the keys or the
    array shapes differ (a file of other networks)."""
    import jax
    from flax import serialization

    try:
        params = serialization.from_bytes(template, data)
    except (KeyError, TypeError) as e:
        raise ValueError(str(e)) from None
    same = jax.tree_util.tree_all(jax.tree_util.tree_map(
        lambda a, b: np.shape(a) == np.shape(b), template, params))
    if not same:
        raise ValueError("array shapes differ from the networks'")
    return params
