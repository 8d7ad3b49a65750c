"""The check every config runs on a field that names one of a few choices (e.g.
VQConfig.head_input, ProxyConfig.sequences): one message format for all of them."""

from __future__ import annotations


def check_choice(owner: str, field: str, value, allowed) -> None:
    """ValueError 'Owner.field must be one of a, b; got 'x'' unless value is in `allowed`."""
    if value not in allowed:
        raise ValueError(f"{owner}.{field} must be one of {', '.join(allowed)}; got {value!r}")
