"""Table-driven validation of the hyperparameter dataclasses (``SFLConfig``, ``MSSConfig``).

A config declares one :class:`Rule` per field (the kinds of value the field takes, a
predicate on the value, and a hint saying what is allowed) and a tuple of cross-field rules;
:func:`validate` checks them in three passes so that every check sees well-typed fields:

1. types: an ``int`` field refuses floats, strings and bools; a ``float`` field takes ints;
   an optional field takes ``None``; a tuple field takes a tuple (or list) of ints;
2. each field's own range (``Rule.ok``);
3. the cross-field rules, in order.

The first failure raises a ``ValueError`` naming the field, the bad value and what is allowed.
Hints are ``str.format`` templates: ``{name}`` is the field and ``{c}`` the config, so a hint
can quote the other fields (``"a multiple of slice_len={c.slice_len}"``).

Example:
    >>> from dataclasses import dataclass
    >>> @dataclass
    ... class Tiny:
    ...     lr: float = 0.1
    ...     def __post_init__(self):
    ...         validate(self, {"lr": Rule((FLOAT,), lambda v: v > 0, "> 0")})
    >>> Tiny(lr="abc")
    Traceback (most recent call last):
    ...
    ValueError: Tiny.lr='abc' must be a number; expected > 0
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Mapping, Sequence
from typing import Any, NamedTuple

__all__ = ["Rule", "CrossRule", "validate", "check_types", "value_kind", "described", "field_help", "INT", "FLOAT",
           "BOOL", "STR", "NONE", "INTS"]

#: value kinds a :class:`Rule` can accept
INT, FLOAT, BOOL, STR, NONE, INTS = "int", "float", "bool", "str", "none", "ints"

_KIND_WORDS = {INT: "an integer", FLOAT: "a number", BOOL: "True or False", STR: "a string", NONE: "None",
               INTS: "a tuple of integers"}


class Rule(NamedTuple):
    """What one config field accepts.

    Attributes:
        kinds: accepted value kinds (:data:`INT`, :data:`FLOAT`, :data:`BOOL`, :data:`STR`,
            :data:`NONE`, :data:`INTS`); a ``FLOAT`` field also takes ints.
        ok: predicate on a value of an accepted kind (``None``: every such value); ``None``
            values of an optional field are not passed to it.
        hint: what is allowed, a ``str.format`` template of ``name`` and ``c`` (the config).
    """

    kinds: tuple[str, ...]
    ok: Callable[[Any], bool] | None
    hint: str


class CrossRule(NamedTuple):
    """A rule between fields, reported against ``field``: ``ok(config)`` must hold."""

    field: str
    ok: Callable[[Any], bool]
    hint: str


def described(default: Any, help: str) -> Any:
    """A dataclass field with a default and its meaning in one line (``metadata["help"]``):
    the command line's ``--help`` shows it beside the field's type and default.

    Example:
        >>> @dataclasses.dataclass
        ... class Tiny:
        ...     lr: float = described(0.1, "learning rate")
        >>> field_help(Tiny)
        {'lr': 'learning rate'}
    """
    return dataclasses.field(default=default, metadata={"help": help})


def field_help(cls: Any) -> dict[str, str]:
    """``{field: its one-line meaning}`` of a config dataclass (``""`` for a field without one)."""
    return {f.name: f.metadata.get("help", "") for f in dataclasses.fields(cls)}


def value_kind(value: Any) -> str | None:
    """The :class:`Rule` kind of ``value`` (``None`` for a value of no accepted kind).

    Example:
        >>> value_kind(True), value_kind(3), value_kind(3.0), value_kind((512, 256)), value_kind([1.5])
        ('bool', 'int', 'float', 'ints', None)
    """
    if value is None:
        return NONE
    if isinstance(value, bool):
        return BOOL
    if isinstance(value, numbers.Integral):
        return INT
    if isinstance(value, numbers.Real):
        return FLOAT
    if isinstance(value, str):
        return STR
    if isinstance(value, (tuple, list)) and all(
            isinstance(v, numbers.Integral) and not isinstance(v, bool) for v in value):
        return INTS
    return None


def _kind_ok(value: Any, kinds: Sequence[str]) -> bool:
    kind = value_kind(value)
    if kind == FLOAT and not math.isfinite(value):
        return False  # NaN and infinities are no setting
    return kind in kinds or (kind == INT and FLOAT in kinds)


def _words(kinds: Sequence[str]) -> str:
    words = [_KIND_WORDS[k] for k in kinds if k != NONE and not (k == INT and FLOAT in kinds)]
    words += ["None"] if NONE in kinds else []
    return words[0] if len(words) == 1 else ", ".join(words[:-1]) + " or " + words[-1]


def _type_error(owner: str, name: str, value: Any, rule: Rule, config: Any) -> ValueError:
    hint = rule.hint.format(name=name, c=config)
    if value_kind(value) == FLOAT and FLOAT in rule.kinds:  # NaN or an infinity
        return ValueError(f"{owner}.{name}={value!r} must be finite; expected {hint}")
    if tuple(rule.kinds) == (BOOL,):
        return ValueError(f"{owner}.{name}={value!r} must be True or False ({hint})")
    return ValueError(f"{owner}.{name}={value!r} must be {_words(rule.kinds)}; expected {hint}")


def check_types(owner: str, values: Mapping[str, Any], rules: Mapping[str, Rule]) -> None:
    """Pass 1 of :func:`validate` on loose ``values`` (e.g. parsed ``--set`` overrides).

    Names without a rule are skipped; hints that quote other fields (``{c.x}``) are shown
    unformatted.

    Raises:
        ValueError: a value of a kind its field does not accept.
    """

    class _Quote:  # stands in for the config: "{c.slice_len}" stays "slice_len"
        def __getattr__(self, item: str) -> str:
            return item

    for name, value in values.items():
        rule = rules.get(name)
        if rule is not None and not _kind_ok(value, rule.kinds):
            raise _type_error(owner, name, value, rule, _Quote())


def validate(config: Any, rules: Mapping[str, Rule], cross: Sequence[CrossRule] = ()) -> None:
    """Check every field of the dataclass ``config`` against ``rules``, then ``cross``.

    A list given for an :data:`INTS` field is stored as a tuple (it is the same setting;
    checkpoints compare configs field by field). Fields without a rule are not checked here:
    each config's tests assert that every field has one.

    Raises:
        ValueError: the first field that breaks a rule, with its value and what is allowed.
    """
    owner = type(config).__name__
    fields = [f.name for f in dataclasses.fields(config)]
    for name in fields:
        rule = rules.get(name)
        value = getattr(config, name)
        if rule is None:
            continue
        if not _kind_ok(value, rule.kinds):
            raise _type_error(owner, name, value, rule, config)
        if isinstance(value, list):
            object.__setattr__(config, name, tuple(value))  # also on frozen dataclasses
    for name in fields:
        rule = rules.get(name)
        value = getattr(config, name)
        if rule is None or rule.ok is None or value is None:
            continue
        if not rule.ok(value):
            raise ValueError(f"{owner}.{name}={value!r} is invalid; expected {rule.hint.format(name=name, c=config)}")
    for rule in cross:
        if not rule.ok(config):
            value = getattr(config, rule.field)
            raise ValueError(f"{owner}.{rule.field}={value!r} is invalid; expected "
                             f"{rule.hint.format(name=rule.field, c=config)}")
