"""The controller registry: names to factories; built-in controllers are imported only when asked for."""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass

from controllers.base import Controller

ControllerFactory = Callable[[int], Controller]
"""``f(seed) -> Controller``."""


@dataclass(frozen=True)
class Entry:
    """One registered controller."""

    summary: str
    """One line for ``cosim run --help``."""
    factory: ControllerFactory
    """Makes the controller for a seed."""
    precompile: Callable[[], None] | None = None
    """Compiles (or loads from numba's cache) the controller's compiled loops; ``None``: it has none."""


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


def register(name: str, summary: str,
             precompile: Callable[[], None] | None = None) -> Callable[[ControllerFactory], ControllerFactory]:
    """Register a controller factory ``f(seed) -> Controller`` under ``name`` (and its :attr:`Entry.precompile`)."""

    def deco(factory: ControllerFactory) -> ControllerFactory:
        _REGISTRY[name] = Entry(summary, factory, precompile)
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
    """Instantiate the controller called ``name``; ``KeyError`` naming the known ones otherwise."""
    _load(name)
    if name not in _REGISTRY:
        raise KeyError(f"unknown controller {name!r}; known: {known_names()}")
    return _REGISTRY[name].factory(seed)


def _load(name: str) -> None:
    mod = BUILTIN_MODULES.get(name)
    if mod is None or name in _REGISTRY:
        return
    try:
        importlib.import_module(mod)
    except ModuleNotFoundError as e:
        if e.name != mod:  # a real missing dependency inside an existing module
            raise
