"""Command lines built from a settings dataclass (``study``, ``dagger``, ``demo``) with jsonargparse.

The dataclass is the one source: its fields are the flags, its docstring's ``Args:`` their help,
and a YAML file of the same fields is accepted by the settings-file flag (``--config FILE``, or
another name where ``--config`` is taken) and printed by ``--print_config`` (which that flag reads
back unchanged). What the documented command lines look like is kept:

* ``--dart-noise 1`` is ``--dart_noise 1`` (jsonargparse names flags by their fields);
* list fields take ``--betas 0.5,0.25,0``, ``--data a.h5 b.h5`` or jsonargparse's ``[a, b]``;
* a bool flag alone (``--quick``, ``--warm-start``) means true (``--quick false`` also works).

Every parse error is one :class:`~mpc_clone.core.errors.InputError` naming the flag.
"""

from __future__ import annotations

import dataclasses
import re
import types
import typing
from collections.abc import Sequence
from typing import Any

from jsonargparse import ActionConfigFile, ArgumentParser

from mpc_clone.core.errors import InputError


def settings_parser(
    cls: type, prog: str, description: str, settings_flag: str = "--config", skip: Sequence[str] = ()
) -> ArgumentParser:
    """A jsonargparse parser of ``cls``'s fields (minus ``skip``) and a settings-file flag."""
    epilog = (
        "Flags take dashes or underscores (--max-epochs = --max_epochs); lists take a,b,c, several values"
        f" or [a, b]; a bool flag alone means true. --print_config writes a file that {settings_flag} reads."
    )
    parser = ArgumentParser(prog=prog, description=description, epilog=epilog, exit_on_error=False)
    parser.add_argument(settings_flag, action=ActionConfigFile, help="a YAML file of these settings")
    parser.add_class_arguments(cls, None, skip=set(skip), fail_untyped=False)
    return parser


def parse_settings(parser: ArgumentParser, cls: type, argv: Sequence[str], skip: Sequence[str] = ()) -> Any:
    """The ``cls`` instance of ``argv`` (``--help``/``--print_config`` print and exit 0)."""
    args = normalise(cls, list(argv))
    try:
        namespace = parser.instantiate(parser.parse_args(args))
    except InputError:
        raise
    except (Exception, SystemExit) as exc:
        if isinstance(exc, SystemExit) and exc.code in (0, None):
            raise
        ours = _cause(exc, InputError)  # a settings class's own check, wrapped by jsonargparse
        if ours is not None:
            raise ours from exc
        raise InputError(one_line(str(exc) if not isinstance(exc, SystemExit) else f"bad arguments {args}")) from exc
    names = {f.name for f in dataclasses.fields(cls)} - set(skip)
    return cls(**{k: v for k, v in vars(namespace).items() if k in names})


def _cause(exc: BaseException, kind: type[BaseException]) -> BaseException | None:
    seen = 0
    while exc is not None and seen < 20:
        if isinstance(exc, kind):
            return exc
        exc, seen = exc.__cause__ or exc.__context__, seen + 1
    return None


# ---------------------------------------------------------------------- the documented spellings
def _unoptional(tp: Any) -> Any:
    if typing.get_origin(tp) in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return args[0] if len(args) == 1 else tp
    return tp


def field_type(cls: type, dotted: str) -> Any:
    """The (non-optional) type of a field, ``budget.scale_sizes`` for nested dataclasses; None if unknown."""
    tp: Any = cls
    for part in dotted.split("."):
        if not (isinstance(tp, type) and dataclasses.is_dataclass(tp)):
            return None
        hints = typing.get_type_hints(tp)
        if part not in hints:
            return None
        tp = _unoptional(hints[part])
    return tp


def _list_item(tp: Any) -> Any | None:
    """The item type of ``list[X]`` / ``tuple[X, ...]``; None for other types."""
    if typing.get_origin(tp) in (list, tuple):
        args = [a for a in typing.get_args(tp) if a is not Ellipsis]
        return args[0] if args else str
    return None


def _item(value: str, item: Any, flag: str) -> Any:
    if item in (int, float):
        try:
            return item(value)
        except ValueError as exc:
            raise InputError(f"{flag} takes {item.__name__} values, got {value!r}") from exc
    return value


def normalise(cls: type, argv: list[str]) -> list[str]:
    """The documented spellings of ``argv`` as jsonargparse reads them (see the module docstring)."""
    import json

    out: list[str] = []
    i = 0
    while i < len(argv):
        token = argv[i]
        if not (token.startswith("--") and len(token) > 2 and token[2].isalpha()):
            out.append(token)
            i += 1
            continue
        name, eq, value = token[2:].partition("=")
        tp = field_type(cls, name.replace("-", "_"))
        if tp is not None or name.replace("-", "_") == "print_config":
            name = name.replace("-", "_")  # an unknown flag keeps its spelling (named as typed)
        flag = f"--{name}"
        item = _list_item(tp)
        if item is not None:
            values = [value] if eq else []
            j = i + 1
            while not eq and j < len(argv) and not argv[j].startswith("--"):
                values.append(argv[j])
                j += 1
            if len(values) == 1 and values[0].lstrip().startswith("["):
                out += [flag, values[0]]  # jsonargparse's own list syntax
            elif values:
                items = [v.strip() for text in values for v in text.split(",") if v.strip()]
                out += [flag, json.dumps([_item(v, item, flag) for v in items])]
            else:
                out.append(flag)  # no value: jsonargparse names the problem
            i = j if not eq else i + 1
            continue
        if tp is bool and not eq and (i + 1 == len(argv) or argv[i + 1].startswith("--")):
            out += [flag, "true"]  # a bool flag alone
            i += 1
            continue
        out.append(f"{flag}={value}" if eq else flag)
        i += 1
    return out


def _dashed(name: str) -> str:
    return "--" + name.replace("_", "-")


def one_line(message: str) -> str:
    """jsonargparse's (multi-line) message as one line naming the flag (in its dashed spelling)."""
    text = " ".join(message.split())
    required = re.search(r"the following arguments are required: (.*)", text)
    if required:
        names = [_dashed(n.strip().lstrip("-")) for n in required.group(1).split(",")]
        return f"{', '.join(names)} {'is' if len(names) == 1 else 'are'} required"
    key = re.search(r'(?:Parser key|Key) "([^"]+)"', message)
    if not key:
        return text[:300]
    flag = _dashed(key.group(1))
    if "is required" in message:
        return f"{flag} is required"
    if "File does not exist" in message:
        path = re.search(r"File does not exist: '?([^']*)'?", message)
        return f"{flag}: file not found: {path.group(1) if path else '?'}"
    nested = re.search(r"NestedArg\(key='([^']+)', val='([^']*)'\)", message)
    given = re.search(r"(?:Given|Got) value: ([^\n]*)", message)
    if nested:
        flag, value = f"{flag}.{nested.group(1).replace('_', '-')}", nested.group(2)
    else:
        value = given.group(1).strip() if given else None
    expected = re.search(r"Expected a ([^\n.]+)", message)
    kind = re.sub(r"<class '([^']+)'>", r"\1", expected.group(1).strip()) if expected else ""
    return f"{flag}: invalid value{f' {value!r}' if value is not None else ''}{f' (expected {kind})' if kind else ''}"
