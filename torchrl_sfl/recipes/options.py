"""Command-line options generated from a config dataclass (``SFLConfig``, ``MSSConfig``).

Every field ``name`` becomes an option ``--name-with-dashes VALUE`` whose ``--help`` line gives
the field's meaning (its ``metadata["help"]``, see
:func:`~torchrl_sfl.agents._validation.described`), its type and its default (the preset's,
resolved by the command before the parser is built). ``--set FIELD=VALUE`` (repeatable) sets
any field too and is applied after the options, so that older command lines keep working.

Values are read as Python literals where possible (``5e-4``, ``(512, 256)``, ``None``), else
kept as strings (``median``); ``true`` / ``false`` / ``none`` / ``null`` are read in any case.
A value of the wrong kind is refused while parsing, with the field's rule (its message names
the field, the value and what is allowed); an unknown field is refused with the closest names.
Ranges and the rules between fields are checked when the config is made, before any env starts.

Example:
    >>> import argparse
    >>> from torchrl_sfl.agents import SFLConfig
    >>> from torchrl_sfl.agents.config import SFL_RULES
    >>> p = argparse.ArgumentParser()
    >>> add_config_options(p, SFLConfig, rules=SFL_RULES, defaults={})
    >>> args = p.parse_args(["--n-add", "4000", "--set", "delta_edge=median"])
    >>> config_overrides(args, SFLConfig, rules=SFL_RULES)
    {'n_add': 4000, 'delta_edge': 'median'}
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import difflib
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from torchrl_sfl.agents._validation import INTS, Rule, check_types

#: the usage line of a command with generated options (the full list would fill a screen)
USAGE = "%(prog)s [-h] [options] [--FIELD VALUE ...] [--set FIELD=VALUE ...]"

__all__ = ["USAGE", "UNSET", "add_config_options", "config_overrides", "given_options", "option_name", "override_items",
           "parse_value", "explain", "normalize_argv", "set_overrides", "command_parser"]


class _Unset:
    """The default of every generated option: the field was not given on the command line."""

    def __repr__(self) -> str:
        return "UNSET"

    def __bool__(self) -> bool:
        return False


UNSET = _Unset()

_WORDS = {"true": True, "false": False, "none": None, "null": None}  # shell habits, any case


def option_name(field: str) -> str:
    """The option of a field: ``n_add`` -> ``--n-add``."""
    return "--" + field.replace("_", "-")


def parse_value(text: str) -> Any:
    """One command-line value: a Python literal where possible, else the string itself.

    Example:
        >>> parse_value("4000"), parse_value("median"), parse_value("None"), parse_value("FALSE")
        (4000, 'median', None, False)
    """
    text = text.strip()
    if text.lower() in _WORDS:
        return _WORDS[text.lower()]
    try:
        return ast.literal_eval(text)
    except (ValueError, SyntaxError):
        return text  # plain strings such as 'median'


def _typed(owner: str, name: str, value: Any, rules: Mapping[str, Rule]) -> Any:
    """``value`` checked against the field's kinds (a lone int is a one-layer tuple for a tuple field)."""
    rule = rules.get(name)
    if rule is not None and INTS in rule.kinds and isinstance(value, int) and not isinstance(value, bool):
        value = (value,)
    check_types(owner, {name: value}, rules)
    return value


class _FieldType:
    """argparse ``type=`` of one field: parse, then check the kind (a wrong kind exits 2 with the rule)."""

    def __init__(self, owner: str, name: str, rules: Mapping[str, Rule], type_name: str) -> None:
        self.owner, self.name, self.rules = owner, name, rules
        self.__name__ = type_name  # argparse names the type in its own messages

    def __call__(self, text: str) -> Any:
        try:
            return _typed(self.owner, self.name, parse_value(text), self.rules)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None


def _groups(cls: type, groups: Sequence[tuple[str, str]]) -> list[tuple[str | None, list[dataclasses.Field]]]:
    """The fields of ``cls`` in order, cut into sections at each group's first field."""
    starts = {first: title for title, first in groups}
    out: list[tuple[str | None, list]] = [(None, [])]
    for f in dataclasses.fields(cls):
        if f.name in starts:
            out.append((starts[f.name], []))
        out[-1][1].append(f)
    return [(t, fs) for t, fs in out if fs]


def add_config_options(
    parser: argparse.ArgumentParser,
    cls: type,
    *,
    rules: Mapping[str, Rule],
    defaults: Mapping[str, Any],
    groups: Sequence[tuple[str, str]] = (),
    aliases: Mapping[str, Sequence[str]] | None = None,
    notes: Mapping[str, str] | None = None,
    title: str | None = None,
) -> None:
    """Add one option per field of the dataclass ``cls`` and ``--set FIELD=VALUE`` to ``parser``.

    Args:
        parser: the command's parser.
        cls: the config dataclass; each field's ``metadata["help"]`` is its help line.

    Keyword Args:
        rules: the config's field rules (``SFL_RULES``): values of the wrong kind are refused
            while parsing.
        defaults: the values the command uses when an option is not given (the preset's and
            the command's own), shown in ``--help``; a field missing here shows the dataclass's.
        groups: ``(title, first field)`` sections of the help (``SFL_FIELD_GROUPS``).
        aliases: more option strings of a field, e.g. ``{"total_frames": ["--frames"]}``.
        notes: a default spelt in words where it is derived, e.g. ``{"frames_per_batch": "16 x num_envs"}``.
        title: the prefix of the help sections' titles (default ``"<class name> fields"``).
    """
    aliases, notes = dict(aliases or {}), dict(notes or {})
    owner = cls.__name__
    title = title or f"{owner} fields"
    for section, fields in _groups(cls, groups):
        group = parser.add_argument_group(f"{title}" + (f": {section}" if section else ""))
        for f in fields:
            type_name = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
            if f.name in notes:
                default = notes[f.name]
            else:
                default = repr(defaults[f.name] if f.name in defaults else f.default)
            meaning = f.metadata.get("help", "")
            text = f"{meaning} [{type_name}; default {default}]".replace("%", "%%")
            kwargs: dict[str, Any] = dict(dest=f.name, default=UNSET, help=text,
                                          type=_FieldType(owner, f.name, rules, type_name))
            if type_name == "bool":
                kwargs.update(nargs="?", const=True, metavar="{true,false}")
            else:
                kwargs.update(metavar="VALUE")
            group.add_argument(option_name(f.name), *aliases.get(f.name, ()), **kwargs)
    parser.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE",
                        help=f"set a field of {owner}, applied after the --FIELD options (repeatable), "
                             "e.g. --set n_add=4000 --set 'sf_hidden=(512, 256)'")


def given_options(args: argparse.Namespace, cls: type) -> dict:
    """The fields given as ``--FIELD VALUE`` options (not ``--set``), in field order."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
            if getattr(args, f.name, UNSET) is not UNSET}


def _unknown(cls: type, names: Iterable[str]) -> ValueError | None:
    fields = [f.name for f in dataclasses.fields(cls)]
    bad = sorted(set(names) - set(fields))
    if not bad:
        return None
    close = {b: difflib.get_close_matches(b, fields, n=3) for b in bad}
    hint = "; ".join(f"{b}: did you mean {', '.join(c)}?" for b, c in close.items() if c)
    return ValueError(f"unknown {cls.__name__} fields {bad}" + (f" ({hint})" if hint else "")
                      + "; --help lists the fields (docs/ablations.md lists the options that were removed)")


def set_overrides(items: Sequence[str], cls: type, *, rules: Mapping[str, Rule]) -> dict:
    """``--set FIELD=VALUE`` items as typed overrides (a repeated field: the last one wins).

    Raises:
        ValueError: an item without ``=``, an unknown field or a value of the wrong kind, named.
    """
    out = {}
    for item in items:
        if "=" not in item:
            raise ValueError(f"--set {item!r}: expected FIELD=VALUE, e.g. --set n_add=4000")
        k, v = item.split("=", 1)
        k = k.strip()
        err = _unknown(cls, [k])
        if err is not None:
            raise ValueError(f"--set {item}: {err}")
        try:
            out[k] = _typed(cls.__name__, k, parse_value(v), rules)
        except ValueError as e:
            raise ValueError(f"--set {item}: {e}") from None
    return out


def config_overrides(args: argparse.Namespace, cls: type, *, rules: Mapping[str, Rule]) -> dict:
    """The fields this command line sets: its ``--FIELD`` options, then its ``--set`` items
    (which win over an option of the same field).

    Raises:
        ValueError: a bad ``--set`` item (see :func:`set_overrides`).
    """
    return {**given_options(args, cls), **set_overrides(getattr(args, "set", []) or [], cls, rules=rules)}


def override_items(args: argparse.Namespace, cls: type, *, rules: Mapping[str, Rule],
                   exclude: Iterable[str] = ()) -> list[str]:
    """The command line's overrides spelt ``FIELD=VALUE`` as ``--set`` takes them: its ``--set``
    items as given, then its ``--FIELD`` options except the ``exclude``-d ones (fields the
    command records under their own flag, e.g. ``--seed``)."""
    exclude = set(exclude)
    items = list(getattr(args, "set", []) or [])
    items += [f"{k}={v!r}" for k, v in given_options(args, cls).items() if k not in exclude]
    return items


def explain(error: ValueError, given: Mapping[str, Any], owner: str) -> ValueError:
    """A config error about a field given as an option (``given``: :func:`given_options`),
    prefixed with that option: ``--num-envs 0: SFLConfig.num_envs=0 is invalid; ...``."""
    text = str(error)
    for name, value in given.items():
        if text.startswith(f"{owner}.{name}="):
            return ValueError(f"{option_name(name)} {value!r}: {text}")
    return error


class HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """The description as written; option help wrapped at spaces only (never inside
    ``--edge-filter`` or ``time-contrastive``)."""

    def _split_lines(self, text: str, width: int) -> list[str]:
        import textwrap

        return textwrap.wrap(" ".join(text.split()), width, break_on_hyphens=False)


def command_parser(prog: str, description: str,
                   parents: Sequence[argparse.ArgumentParser] = ()) -> argparse.ArgumentParser:
    """A recipe's parser: its description as written, a short usage line, and no abbreviated
    options (``--n-ad`` must not silently mean ``--n-add``)."""
    return argparse.ArgumentParser(prog=prog, usage=USAGE, description=description, allow_abbrev=False,
                                   formatter_class=HelpFormatter, parents=list(parents))


def normalize_argv(parser: argparse.ArgumentParser, argv: Sequence[str]) -> list[str]:
    """Accept a field's option spelt with underscores too: ``--n_add 7`` is ``--n-add 7``."""
    known = set(parser._option_string_actions)
    out = []
    for a in argv:
        if a.startswith("--") and "_" in a.split("=", 1)[0]:
            head, sep, tail = a.partition("=")
            dashed = head.replace("_", "-")
            if head not in known and dashed in known:
                a = dashed + sep + tail
        out.append(a)
    return out
