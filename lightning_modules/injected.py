"""Plain-type records of injected objects (a net, an optimiser or scheduler factory).

LightningCLI stores a module's hyperparameters as the config it parsed: an injected object is
``{"class_path": ..., "init_args": {...}}``. A module built directly in Python gets the same record
from :func:`describe`, so every checkpoint holds plain types and rebuilds the same way.
"""

from __future__ import annotations

import functools
import inspect
from typing import Any


def class_path(cls: type) -> str:
    """``module.QualName`` of a class, as a config's ``class_path``."""
    return f"{cls.__module__}.{cls.__qualname__}"


def _init_params(cls: type) -> list[str] | None:
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    try:
        params = inspect.signature(cls).parameters.values()
    except (TypeError, ValueError):
        return None
    return [p.name for p in params if p.kind in kinds]


def _defaults(cls: type) -> dict[str, Any]:
    """Plain default values of the parameters of ``cls`` (the ones without a default are skipped)."""
    try:
        params = inspect.signature(cls).parameters.values()
    except (TypeError, ValueError):
        return {}
    out = {p.name: p.default for p in params if p.default is not inspect.Parameter.empty and _plain(p.default)}
    return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}


def _plain(value: Any) -> bool:
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    if isinstance(value, (list, tuple)):
        return all(_plain(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v) for k, v in value.items())
    return False


def describe(obj: Any) -> dict[str, Any] | str | None:
    """The ``class_path``/``init_args`` record of ``obj``, or ``repr(obj)`` when it has none.

    * ``None`` stays ``None``;
    * a class (``torch.optim.AdamW``) gives its ``class_path`` and its defaults as ``init_args``;
    * ``functools.partial(cls, **kwargs)`` gives ``class_path`` and the defaults updated with the
      keywords as ``init_args``;
    * an instance (a net) gives ``class_path`` and ``init_args`` read back from its attributes: every
      constructor parameter must be an attribute of the same name (the nets in ``components`` are).

    Anything else (a lambda, an object hiding its arguments) is recorded as its ``repr``: readable
    in the hyperparameters, not rebuildable from them.
    """
    if obj is None:
        return None
    # complete init_args, as LightningCLI writes them: jsonargparse carries the init_args of a
    # default class over to another class given with some init_args only
    if isinstance(obj, type):
        return {"class_path": class_path(obj), "init_args": _defaults(obj)}
    if isinstance(obj, functools.partial):
        if isinstance(obj.func, type) and not obj.args and _plain(obj.keywords):
            return {"class_path": class_path(obj.func), "init_args": {**_defaults(obj.func), **obj.keywords}}
        return repr(obj)
    if inspect.isroutine(obj):
        return repr(obj)
    names = _init_params(type(obj))
    if names is None or not all(hasattr(obj, name) for name in names):
        return repr(obj)
    init_args = {name: getattr(obj, name) for name in names}
    if not _plain(init_args):
        return repr(obj)
    init_args = {k: list(v) if isinstance(v, tuple) else v for k, v in init_args.items()}
    return {"class_path": class_path(type(obj)), "init_args": init_args}


def is_record(value: Any) -> bool:
    """True for a ``class_path`` record (what a config or :func:`describe` gives)."""
    return isinstance(value, dict) and isinstance(value.get("class_path"), str)
