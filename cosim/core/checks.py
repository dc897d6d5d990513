"""Checks of user input shared by every entry point; each raises :class:`UserError` with one line.

The line names the input (``--flag``, or ``file: field``), its value and what was expected, so the CLI
prints it and exits with code 2. docs/reliability.md lists where each is used.
"""

from __future__ import annotations

import math
import os
import re
import sys
from pathlib import Path

from cosim.core.errors import UserError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

SEED_MAX = 2**31 - 1
"""Largest seed SUMO's ``--seed`` takes (a C int)."""
KEY_CHUNK = re.compile(r"[A-Za-z0-9_.\-]+")
"""An id that is one zenoh key-expression chunk and a file name."""
KEY_CHUNK_MAX = 100
"""Longest run or AV id [characters]."""


def shown(value: object) -> str:
    """``repr(value)`` cut to 200 characters (an int beyond Python's digit limit as its size)."""
    try:
        text = repr(value)
    except ValueError:
        text = f"<an integer of {value.bit_length()} bits>"  # type: ignore[attr-defined]
    return text[:200]


def fail(name: str, value: object, expected: str) -> UserError:
    """The error of ``name`` = ``value``: expected ``expected``."""
    return UserError(f"{name} {shown(value)}: expected {expected}")


def finite(name: str, value: float, unit: str = "") -> float:
    """A finite number (no NaN, no infinity)."""
    if not isinstance(value, int | float) or isinstance(value, bool) or not math.isfinite(value):
        raise fail(name, value, f"a finite number{' of ' + unit if unit else ''}")
    return float(value)


def positive(name: str, value: float, unit: str = "") -> float:
    """A finite number > 0."""
    if not isinstance(value, int | float) or isinstance(value, bool) or not (math.isfinite(value) and value > 0):
        raise fail(name, value, f"a positive number{' of ' + unit if unit else ''}")
    return float(value)


def non_negative(name: str, value: float, unit: str = "") -> float:
    """A finite number ≥ 0."""
    if not isinstance(value, int | float) or isinstance(value, bool) or not (math.isfinite(value) and value >= 0):
        raise fail(name, value, f"a non-negative number{' of ' + unit if unit else ''}")
    return float(value)


def positive_int(name: str, value: int, what: str = "") -> int:
    """An integer ≥ 1."""
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise fail(name, value, f"a positive integer{' (' + what + ')' if what else ''}")
    return value


def seed(name: str, value: int) -> int:
    """A seed SUMO accepts: an integer in [0, 2**31 - 1]."""
    if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value <= SEED_MAX:
        raise fail(name, value, f"an integer in 0..{SEED_MAX} (SUMO's --seed range)")
    return value


def key_chunk(name: str, value: str) -> str:
    """An id that is one zenoh key-expression chunk and a file name: letters, digits, ``_ . -``."""
    if not isinstance(value, str) or not KEY_CHUNK.fullmatch(value) or len(value) > KEY_CHUNK_MAX \
            or value in (".", ".."):
        raise fail(name, value, f"1 to {KEY_CHUNK_MAX} letters, digits, '_', '.' or '-' (it is part of bus keys)")
    return value


def existing_file(name: str, path: Path, what: str = "file") -> Path:
    """A path to an existing, readable file."""
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{name} {p}: a folder; expected a {what}")
    if not p.is_file():
        raise UserError(f"{name} {p}: no such {what}")
    if not os.access(p, os.R_OK):
        raise UserError(f"{name} {p}: not readable; expected a readable {what}")
    return p


def writable_file(name: str, path: Path, force: bool = False) -> Path:
    """A path a new file can be written to (its folder exists or can be made); an existing file only with ``force``."""
    p = Path(path)
    if p.is_dir():
        raise UserError(f"{name} {p}: a folder; expected a file path")
    if p.exists() and not force:
        raise UserError(f"{name} {p}: exists; pass --force to overwrite it, or choose another path")
    _creatable(name, p.parent)
    return p


def new_folder(name: str, path: Path, force: bool = False, markers: tuple[str, ...] = ()) -> Path:
    """A folder for new output: absent, or empty, or (with ``force``) an earlier output of the same kind.

    ``markers`` are the files that make a folder an earlier output (a run's ``config.json``, say); with
    ``force`` only such a folder (or an empty one) is reused, never an unrelated non-empty folder.
    """
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise UserError(f"{name} {p}: an existing file; expected a folder for the output")
    if p.is_dir():
        try:
            entries = list(p.iterdir())
        except OSError as e:
            raise UserError(f"{name} {p}: cannot read the folder ({e.strerror})") from None
        earlier = [m for m in markers if (p / m).exists()]
        if entries and not force:
            what = f"holds an earlier run ({earlier[0]})" if earlier else "a folder that is not empty"
            raise UserError(f"{name} {p}: {what}; pass --force to replace it, or choose another folder")
        if entries and not earlier:
            raise UserError(f"{name} {p}: a non-empty folder that is not an earlier output; choose another folder")
        if not os.access(p, os.W_OK | os.X_OK):
            raise UserError(f"{name} {p}: folder not writable")
        return p
    _creatable(name, p)
    return p


def _creatable(name: str, folder: Path) -> None:
    """``folder`` exists and is writable, or its nearest existing parent is a writable folder."""
    q = Path(os.path.abspath(folder))
    while not q.exists():
        q = q.parent
    if not q.is_dir():
        raise UserError(f"{name} {folder}: {q} is a file, not a folder")
    if not os.access(q, os.W_OK | os.X_OK):
        raise UserError(f"{name} {folder}: {q} is not writable")


def read_toml(path: Path) -> dict:
    """A TOML file's tables; :class:`UserError` naming the file when it cannot be read or parsed."""
    try:
        return tomllib.loads(Path(path).read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, RecursionError, ValueError) as e:
        # RecursionError: arrays/tables nested too deeply; ValueError: an integer beyond 4300 digits
        raise UserError(f"{path}: not valid TOML: {str(e) or type(e).__name__}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise UserError(f"{path}: cannot read: {e}") from None
