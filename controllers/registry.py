"""The controller registry: names to factories; built-in controllers are imported only when asked for.

A controller is named by a *spec*: its registered name, optionally followed by options that set fields
of its config dataclass, ``NAME[:key=value[,key=value...]]`` (:func:`parse_spec`), e.g. ``aif:vfe=off``
or ``aif:refine_predictor=on,threshold=6``.
"""

from __future__ import annotations

import dataclasses
import importlib
import math
import re
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from controllers.base import Controller

ControllerFactory = Callable[..., Controller]
"""``f(seed) -> Controller``; a factory registered with a ``config`` class also takes ``config=``."""


@dataclass(frozen=True)
class Entry:
    """One registered controller."""

    summary: str
    """One line for ``cosim run --help``."""
    factory: ControllerFactory
    """Makes the controller for a seed."""
    precompile: Callable[[], None] | None = None
    """Compiles (or loads from numba's cache) the controller's compiled loops; ``None``: it has none."""
    config: type | None = None
    """The controller's config dataclass (what a spec's options set); ``None``: it takes no options."""


_REGISTRY: dict[str, Entry] = {}
BUILTIN_MODULES = {
    "reference": "controllers.reference",
    "aif": "controllers.aif",
    "mpc": "controllers.mpc",
    "slow": "controllers.faulty",
    "crash": "controllers.faulty",
}
"""Built-in controller names → the module that registers each; imported only when asked for, so a
process that runs the reference controller never pays for importing torch."""


def register(name: str, summary: str, precompile: Callable[[], None] | None = None,
             config: type | None = None) -> Callable[[ControllerFactory], ControllerFactory]:
    """Register a controller factory under ``name`` (with its :attr:`Entry.precompile` and :attr:`Entry.config`).

    With ``config`` the factory is ``f(seed, config=None)``: it gets the config a spec's options make.
    """

    def deco(factory: ControllerFactory) -> ControllerFactory:
        _REGISTRY[name] = Entry(summary, factory, precompile, config)
        return factory

    return deco


def known_names() -> list[str]:
    """Names ``make_controller`` accepts, without importing any controller module."""
    return sorted(set(BUILTIN_MODULES) | set(_REGISTRY))


def available() -> dict[str, str]:
    """Controller names with their one-line summaries (imports every built-in)."""
    for name in BUILTIN_MODULES:
        _load(name)
    return {k: v.summary for k, v in sorted(_REGISTRY.items())}


def precompile() -> None:
    """Compile the registered controllers' numba loops into numba's cache, or load them from it.

    ``make install`` and the test session run it, so that controller processes started together do not
    each compile the same loops (seconds each, the first time).
    """
    available()
    for entry in list(_REGISTRY.values()):
        if entry.precompile is not None:
            entry.precompile()


def make_controller(name: str, seed: int) -> Controller:
    """Instantiate the controller a spec names (:func:`parse_spec`).

    ``KeyError`` naming the known ones for an unknown name, ``ValueError`` for a bad option.
    """
    base, config = parse_spec(name)
    if config is None:
        return _REGISTRY[base].factory(seed)
    return _REGISTRY[base].factory(seed, config=config)


_TRUE = {"on", "true", "yes", "1"}
_FALSE = {"off", "false", "no", "0"}


def parse_spec(spec: str, extra: tuple[str, ...] = ()) -> tuple[str, Any]:
    """Split a controller spec ``NAME[:key=value,...]`` into the name and the config its options make.

    Returns ``(name, None)`` without options (the controller's defaults; no controller module is imported)
    and for a name in ``extra`` (names that are not registered controllers, e.g. ``sumo``, which take none).
    A key is a field of the controller's config dataclass, a dotted path into a nested one
    (``vfe.threshold``), or a field name that occurs in exactly one nested config (``threshold``). A nested
    config with an ``enabled`` field takes a boolean for it (``vfe=off``). Values parse by the field's
    type: booleans ``on/off/true/false/yes/no/1/0``, ints, floats, strings of a ``Literal``, ``none`` for an
    optional field, tuples as ``/``-separated items (``local_std=2/0.3``).

    ``KeyError`` for an unknown controller name; ``ValueError`` with a one-line reason for a bad option.
    """
    base, sep, opts = spec.partition(":")
    base = base.strip()
    if base in extra and base not in BUILTIN_MODULES and base not in _REGISTRY:
        if sep:
            raise ValueError(f"{base!r} takes no options")
        return base, None
    _load(base)
    if base not in _REGISTRY:
        raise KeyError(f"unknown controller {base!r}; expected {_choices(extra)}")
    if not sep:
        return base, None
    cls = _REGISTRY[base].config
    if cls is None:
        raise ValueError(f"controller {base!r} takes no options")
    if not opts.strip():
        raise ValueError("expected key=value[,key=value...] after ':'")
    config = cls()
    seen: set[str] = set()
    for part in opts.split(","):
        key, eq, value = part.partition("=")
        key, value = key.strip(), value.strip()
        if not eq or not key:
            raise ValueError(f"option {part.strip()!r}: expected key=value")
        path = _resolve(cls, key)
        if ".".join(path) in seen:
            raise ValueError(f"option {key!r} given twice")
        seen.add(".".join(path))
        config = _set(config, path, value, key)
    return base, config


FAULT_MODULE = "controllers.faulty"
"""The module of the fault-injection controllers (for tests and bench/faults.py, not for driving)."""


def _choices(extra: tuple[str, ...]) -> str:
    """The controller names a user chooses from, the fault-injection ones labelled as such."""
    faults = sorted(n for n, m in BUILTIN_MODULES.items() if m == FAULT_MODULE)
    names = [n for n in known_names() if n not in faults] + list(extra)
    return f"one of {', '.join(names)} (fault injection for tests: {', '.join(faults)})"


def check_spec(spec: str, where: str, extra: tuple[str, ...] = ()) -> None:
    """:func:`parse_spec`, its errors as one :class:`~cosim.core.errors.UserError` line naming ``where``."""
    from cosim.core.errors import UserError

    try:
        parse_spec(spec, extra)
    except KeyError as e:
        raise UserError(f"{where} {spec!r}: {e.args[0]}") from None
    except ValueError as e:
        raise UserError(f"{where} {spec!r}: {e}") from None


def spec_problem(spec: str, extra: tuple[str, ...] = ()) -> str | None:
    """What a good spec would be when ``spec`` is bad (for "expected ..." messages); ``None`` when it is good."""
    try:
        parse_spec(spec, extra)
    except (KeyError, ValueError) as e:
        return f"a controller NAME[:key=value,...] ({e.args[0]})"
    return None


def spec_slug(spec: str) -> str:
    """A folder-name form of a controller spec: ``aif:vfe=off,lr=0.1`` → ``aif_vfe-off_lr-0.1``."""
    return re.sub(r"[^A-Za-z0-9.+-]+", "_", spec.replace("=", "-")).strip("_")


def _fields(cls: type) -> dict[str, Any]:
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls)}


def _resolve(cls: type, key: str) -> list[str]:
    """The field path a key names in ``cls`` (see :func:`parse_spec`)."""
    fields = _fields(cls)
    if "." in key:
        path, c = key.split("."), cls
        for i, k in enumerate(path):
            f = _fields(c) if dataclasses.is_dataclass(c) else {}
            if k not in f:
                raise ValueError(f"unknown option {key!r}: {'.'.join(path[:i]) or cls.__name__} has no field {k!r}")
            c = f[k]
        return path
    if key in fields:
        return [key]
    found = [[n, key] for n, t in fields.items() if dataclasses.is_dataclass(t) and key in _fields(t)]
    if len(found) == 1:
        return found[0]
    if found:
        raise ValueError(f"option {key!r} is ambiguous: {' or '.join('.'.join(p) for p in found)}")
    nested = [f"{n}.*" for n, t in fields.items() if dataclasses.is_dataclass(t)]
    raise ValueError(f"unknown option {key!r} of {cls.__name__}; expected one of {', '.join([*fields, *nested])}")


def _set(config: Any, path: list[str], value: str, key: str) -> Any:
    """``config`` with the field at ``path`` set to ``value`` parsed by its type."""
    name, rest = path[0], path[1:]
    typ = _fields(type(config))[name]
    if rest:
        return dataclasses.replace(config, **{name: _set(getattr(config, name), rest, value, key)})
    if dataclasses.is_dataclass(typ):
        if "enabled" not in _fields(typ):
            raise ValueError(f"option {key!r}: {name} is a group of settings; expected one of its fields "
                             f"({', '.join(_fields(typ))})")
        return dataclasses.replace(config, **{name: dataclasses.replace(getattr(config, name),
                                                                        enabled=_value(bool, value, key))})
    try:
        return dataclasses.replace(config, **{name: _value(typ, value, key)})
    except (ValueError, TypeError) as e:  # the config's own check (__post_init__)
        if str(e).startswith("option "):
            raise
        raise ValueError(f"option {key!r} = {value!r}: rejected by {type(config).__name__}: "
                         f"{str(e).split(': ' + type(config).__name__ + '(')[0][:200]}") from None


def _value(typ: Any, text: str, key: str) -> Any:
    """``text`` parsed as a value of type ``typ``; ``ValueError`` naming the option and what was expected."""
    origin, args = typing.get_origin(typ), typing.get_args(typ)
    if origin in (typing.Union, types.UnionType):
        if type(None) in args and text.lower() == "none":
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _value(a, text, key)
            except ValueError as e:
                errors.append(str(e).rsplit("expected ", 1)[-1])
        raise ValueError(f"option {key!r} = {text!r}: expected {' or '.join([*errors, 'none'])}")
    if origin is typing.Literal:
        if text in args:
            return text
        raise ValueError(f"option {key!r} = {text!r}: expected one of {', '.join(map(str, args))}")
    if origin is tuple:
        items = [t for t in text.split("/")]
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_value(args[0], t, key) for t in items)
        if len(items) != len(args):
            raise ValueError(f"option {key!r} = {text!r}: expected {len(args)} '/'-separated values")
        return tuple(_value(a, t, key) for a, t in zip(args, items, strict=True))
    if typ is bool:
        if text.lower() in _TRUE:
            return True
        if text.lower() in _FALSE:
            return False
        raise ValueError(f"option {key!r} = {text!r}: expected on or off")
    if typ is int:
        try:
            return int(text)
        except ValueError:
            raise ValueError(f"option {key!r} = {text!r}: expected an integer") from None
    if typ is float:
        try:
            v = float(text)
        except ValueError:
            v = math.nan
        if not math.isfinite(v):
            raise ValueError(f"option {key!r} = {text!r}: expected a finite number")
        return v
    if typ is str:
        return text
    raise ValueError(f"option {key!r}: a field of type {typ} cannot be set from a spec")


def _load(name: str) -> None:
    mod = BUILTIN_MODULES.get(name)
    if mod is None or name in _REGISTRY:
        return
    try:
        importlib.import_module(mod)
    except ModuleNotFoundError as e:
        if e.name != mod:  # a real missing dependency inside an existing module
            raise
