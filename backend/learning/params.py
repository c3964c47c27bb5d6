"""Checks shared by the parameter dataclasses (:class:`~backend.learning.pipeline.LearningParams`,
:class:`~backend.learning.policy.PolicyParams`): they arrive as JSON from the CLI and REST."""

from __future__ import annotations

import math
import numbers
from collections.abc import Sequence
from dataclasses import fields
from functools import cache
from types import UnionType
from typing import Any, Union, get_args, get_origin, get_type_hints

import numpy as np

_KIND_NAMES: dict[type, str] = {
    bool: "true or false",
    int: "an integer",
    float: "a number",
    str: "a string",
    dict: "an object",
}


@cache
def _field_kinds(cls: type) -> dict[str, tuple[type, ...]]:
    """Per field of dataclass ``cls``, the types its annotation allows (resolved once: it is
    slow, and parameters are built per request)."""
    hints = get_type_hints(cls)
    out = {}
    for f in fields(cls):
        hint = hints[f.name]
        members = get_args(hint) if get_origin(hint) in (Union, UnionType) else (hint,)
        out[f.name] = tuple(get_origin(t) or t for t in members)
    return out


def check_field_types(params: Any, *, what: str) -> None:
    """Refuse a field value of the wrong kind, by name (``what``: e.g. "learning parameter").

    ``"False"`` for a switch would otherwise read as on, and ``"0.5"`` for a number fail deep
    inside learning. Integers pass where a number is asked for; booleans never pass as numbers.
    """
    # Declared ``type``: mypy does not see ``type[Any]`` as Hashable (python/mypy#11470).
    cls: type = type(params)
    for name, allowed in _field_kinds(cls).items():
        value = getattr(params, name)
        if value is None:
            ok = type(None) in allowed
        elif isinstance(value, (bool, np.bool_)):
            ok = bool in allowed
        elif isinstance(value, numbers.Integral):
            ok = int in allowed or float in allowed
        elif isinstance(value, numbers.Real):
            ok = float in allowed
        else:
            ok = isinstance(value, tuple(t for t in allowed if t not in (int, float, bool)))
        if not ok:
            kinds = [_KIND_NAMES.get(t, t.__name__) for t in allowed if t is not type(None)]
            raise ValueError(f"{what} {name} must be {' or '.join(kinds)}, got {value!r}")


def check_range(name: str, value: float | None, *, lo: float = 0.0, hi: float = math.inf) -> None:
    """Refuse a number outside ``[lo, hi]`` (NaN included), naming the parameter; None passes."""
    if value is not None and not lo <= value <= hi:
        where = f"at least {lo:g}" if hi == math.inf else f"in [{lo:g}, {hi:g}]"
        raise ValueError(f"{name} must be {where}, got {value!r}")


def check_choice(name: str, value: object, allowed: Sequence[object]) -> None:
    """Refuse a value that is not one of ``allowed``, naming the parameter and the choices."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(map(repr, allowed))}, got {value!r}")
