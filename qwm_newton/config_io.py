"""One serialisation of the project's typed configs: dataclasses to JSON-able dicts and back.

:func:`to_dict` writes a config (nested dataclasses included) with tuples as lists; :func:`from_dict`
rebuilds it, recursing into fields whose type is a dataclass, turning lists back into tuples where the
field is a tuple, and refusing unknown keys with a one-line :class:`~qwm_newton.errors.QwmInputError`
(missing keys take the field's default). The world-model, PPO and QWM run configs all go through it.
:func:`check_choices` checks every ``Literal[...]`` field of a config against its own annotation, so the
allowed values are written once, in the type.
"""

from __future__ import annotations

import dataclasses
import typing
from collections.abc import Mapping
from typing import Any, TypeVar

from qwm_newton.errors import QwmInputError

C = TypeVar("C")


def to_dict(config: Any) -> dict[str, Any]:
    """``config`` (a dataclass instance) as a nested plain dict with lists for tuples."""

    def plain(value):
        if isinstance(value, dict):
            return {k: plain(v) for k, v in value.items()}
        if isinstance(value, (list, tuple)):
            return [plain(v) for v in value]
        return value

    return plain(dataclasses.asdict(config))


def from_dict(cls: type[C], data: Mapping[str, Any], what: str = "config") -> C:
    """Inverse of :func:`to_dict` for dataclass ``cls``; ``what`` names it in errors ("PPO config")."""
    if not isinstance(data, Mapping):
        raise QwmInputError(f"{what} must be a mapping, not {type(data).__name__}")
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - set(fields))
    if unknown:
        raise QwmInputError(f"unknown {what} key(s): {', '.join(unknown)}")
    hints = typing.get_type_hints(cls)
    kwargs: dict[str, Any] = {}
    for key, value in data.items():
        hint = hints[key]
        if dataclasses.is_dataclass(hint):
            kwargs[key] = from_dict(hint, value, f"{what} '{key}'")
        elif isinstance(value, list) and _is_tuple(hint):
            kwargs[key] = tuple(value)
        else:
            kwargs[key] = value
    return cls(**kwargs)


def _is_tuple(hint) -> bool:
    """Whether ``hint`` is a tuple type, or an optional one (``tuple[int, ...] | None``)."""
    if typing.get_origin(hint) is tuple or hint is tuple:
        return True
    return any(_is_tuple(arg) for arg in typing.get_args(hint) if arg is not type(None)) if typing.get_args(hint) else False


def check_choices(config: Any, prefix: str = "") -> None:
    """Raise :class:`QwmInputError` if a ``Literal[...]`` field of dataclass ``config`` (nested dataclasses
    included, named ``section.field``) holds a value its annotation does not list."""
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        value = getattr(config, f.name)
        if dataclasses.is_dataclass(value):
            check_choices(value, f"{prefix}{f.name}.")
        elif typing.get_origin(hints[f.name]) is typing.Literal:
            allowed = typing.get_args(hints[f.name])
            if value not in allowed:
                choices = " or ".join(repr(a) for a in allowed)
                raise QwmInputError(f"config field {prefix}{f.name} must be {choices}, not {value!r}")
