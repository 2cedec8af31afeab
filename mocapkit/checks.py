"""Configs validate themselves: field rules checked in ``__post_init__``, so a bad value is a
`UsageError` naming the field and what it may be, before any work starts.

    def __post_init__(self) -> None:
        check_fields(self, steps=at_least(1), lr=above(0.0), device=one_of("auto", "cpu"))
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable

from mocapkit.errors import UsageError


@dataclass(frozen=True)
class Rule:
    """``test(value)`` is True for allowed values; ``allowed`` says which in words."""

    test: Callable[[Any], bool]
    allowed: str


def _number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def at_least(low: float) -> Rule:
    return Rule(lambda v: _number(v) and v >= low, f">= {low}")


def above(low: float) -> Rule:
    return Rule(lambda v: _number(v) and v > low, f"> {low}")


def between(low: float, high: float, low_open: bool = False) -> Rule:
    """low <= value <= high (low < value with ``low_open``)."""
    return Rule(lambda v: _number(v) and (v > low if low_open else v >= low) and v <= high,
                f"in {'(' if low_open else '['}{low}, {high}]")


def one_of(*values: Any) -> Rule:
    return Rule(lambda v: v in values, "one of " + ", ".join(map(repr, values)))


def optional(rule: Rule) -> Rule:
    """None, or what ``rule`` allows."""
    return Rule(lambda v: v is None or rule.test(v), f"None or {rule.allowed}")


def check_fields(config: Any, **rules: Rule) -> None:
    """Raise `UsageError` for the first field of ``config`` that breaks its rule."""
    for name, rule in rules.items():
        value = getattr(config, name)
        if not rule.test(value):
            raise UsageError(f"{type(config).__name__}.{name} = {value!r}: must be "
                             f"{rule.allowed}")
