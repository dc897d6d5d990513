"""Study files (TOML): the axes of a study and what every episode gets, validated; its episodes.

Example::

    name = "parking"
    scenarios = ["parking-6x4", "parking-10x6"]    # built-in names or scenario files, or tables
                                                   # { scenario = "...", grid = { avs = [3] } }: own axes
    controllers = ["aif", "mpc"]
    seeds = { first = 1, count = 100 }             # or a list: [1, 2, 7]
    [grid]                                         # optional axes applied to every scenario
    demand_scale = [0.5, 1.0, 2.0]                 # multiplies every flow's vehs_per_hour
    plant = [{}, { steer_gain = 0.6, throttle_gain = 0.7 }]   # [plant] tables ({}: nominal)
    [episode]
    deadline_ms = 250
    timeout_s = 600
    retries = 1
    all_steps = false                              # cosim run --all-steps

Every mistake is a :class:`UserError` naming the file, the field, the value and what was expected.

Over 400 lines: the study format and its validation stay together, so every rule a study file must
follow is in one module.
"""

from __future__ import annotations

import json
import math
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from cosim.core import checks
from cosim.core.errors import UserError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

AXES = {
    "demand_scale": "x",
    "demand_vph": "d",
    "avs": "av",
    "plant": "plant-",
}
"""Grid axes → their tag in cell names: ``demand_scale`` multiplies every flow, ``demand_vph`` sets the total
human demand [veh/h] split over the flows in proportion to the file's, ``avs`` the AV count, ``plant`` the
scenario's ``[plant]`` table (the plant mismatch, docs/mismatch.md; ``{}`` the nominal plant)."""
EPISODE_FIELDS = {"deadline_ms", "timeout_s", "retries", "steps", "all_steps", "fallback", "cpus"}


@dataclass(frozen=True)
class EpisodeSettings:
    """What every episode of a study gets."""

    deadline_ms: float = 250.0
    """Per-step command deadline passed to ``cosim run`` [ms]."""
    timeout_s: float = 600.0
    """An episode running longer is stopped and counts as a failed attempt [s]."""
    retries: int = 1
    """Failed attempts run again this many times before the episode is recorded as failed."""
    steps: int | None = None
    """Time limit passed to ``cosim run --steps`` (None: the scenario's) [steps]."""
    all_steps: bool = False
    """``cosim run --all-steps``: every episode runs its whole time limit (AVs leave at their road's end)."""
    fallback: str = "brake"
    """``cosim run --fallback``."""
    cpus: float = 1.0
    """CPUs Ray reserves per episode (the simulator and its controllers, which take turns in lockstep)."""


@dataclass(frozen=True)
class Cell:
    """One scenario variant (the scenario with one value per grid axis) and one controller."""

    scenario: str
    """The scenario's name (a built-in name or the file's stem)."""
    source: Path
    """The scenario file."""
    axes: tuple[tuple[str, float | int | str], ...]
    """(axis, value) in the order of :data:`AXES`; a ``plant`` value is its :func:`plant_value` text."""
    controller: str

    @property
    def variant(self) -> str:
        """The scenario variant's name: the scenario, then each axis's tag and value."""
        return self.scenario + "".join(f"-{AXES[k]}{_plant_tag(v) if k == 'plant' else _num(v)}"
                                       for k, v in self.axes)

    @property
    def name(self) -> str:
        """Folder name of the cell: the variant, then the controller spec (``aif:vfe=off`` → ``aif_vfe-off``)."""
        return f"{self.variant}-{re.sub(r'[^A-Za-z0-9.+-]+', '_', self.controller.replace('=', '-')).strip('_')}"


@dataclass(frozen=True)
class Episode:
    """One seeded run of one cell."""

    cell: Cell
    seed: int

    @property
    def key(self) -> str:
        """``CELL/sSEED``: the episode's folder under the study's output folder."""
        return f"{self.cell.name}/s{self.seed}"


@dataclass(frozen=True)
class Study:
    """A validated study file."""

    name: str
    source: str
    scenarios: tuple[str, ...]
    controllers: tuple[str, ...]
    seeds: tuple[int, ...]
    grid: dict[str, tuple] = field(default_factory=dict)
    episode: EpisodeSettings = field(default_factory=EpisodeSettings)
    files: dict[str, Path] = field(default_factory=dict)
    """Scenario name → its file."""
    own_grid: dict[str, dict[str, tuple]] = field(default_factory=dict)
    """Scenario name → its own axes (a ``scenarios`` entry's ``grid``), replacing the study's same axes."""

    def grid_of(self, scenario: str) -> dict[str, tuple]:
        """The axes of one scenario: the study's ``[grid]`` with the scenario's own axes replacing them."""
        return {**self.grid, **self.own_grid.get(scenario, {})}

    def cells(self) -> list[Cell]:
        """Every cell: scenarios × grid values × controllers."""
        out = []
        for s in self.scenarios:
            grid = self.grid_of(s)
            combos: list[tuple] = [()]
            for k in AXES:
                if k in grid:
                    combos = [(*c, (k, v)) for c in combos for v in grid[k]]
            out += [Cell(s, self.files[s], c, ctl) for c in combos for ctl in self.controllers]
        return out

    def episodes(self) -> list[Episode]:
        """Every episode, seed-major (every cell gets a seed before any gets the next)."""
        cells = self.cells()
        return [Episode(c, s) for s in self.seeds for c in cells]


def _num(v: float | int | str) -> str:
    return f"{v:g}" if isinstance(v, float) else str(v)


def plant_value(table: dict) -> str:
    """A ``[plant]`` table as the plant axis's value (``nominal`` for an empty table).

    ``field=value`` joined by ``,`` in the order of :data:`~cosim.core.mismatch.MISMATCH_FIELDS`.
    """
    from cosim.core.mismatch import MISMATCH_FIELDS

    return ",".join(f"{k}={_num(table[k])}" for k in MISMATCH_FIELDS if k in table) or "nominal"


def plant_table(value: str) -> dict:
    """The ``[plant]`` table of a :func:`plant_value` (``delay_steps`` an integer, the others numbers)."""
    if value == "nominal":
        return {}
    out: dict = {}
    for part in value.split(","):
        k, _, v = part.partition("=")
        out[k] = int(v) if k == "delay_steps" else float(v)
    return out


def _plant_tag(value: str) -> str:
    """The plant value in a folder name: ``steer_gain0.6-throttle_gain0.7`` (no ``,`` or ``=``)."""
    return value.replace("=", "").replace(",", "-")


class _Reader:
    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, fld: str, value: Any, expected: str) -> UserError:
        return UserError(f"{self.source}: {fld} = {_show(value)}: expected {expected}")

    def number(self, fld: str, v: Any, kind: type, positive: bool = True) -> Any:
        ok = isinstance(v, (int, float) if kind is float else int) and not isinstance(v, bool)
        ok = ok and (kind is int or math.isfinite(v)) and (not positive or v > 0)
        if not ok:
            what = "a positive" if positive else ("an" if kind is int else "a")
            raise self.fail(fld, v, f"{what} {'number' if kind is float else 'integer'}")
        return float(v) if kind is float else v


def _show(v: Any) -> str:
    if isinstance(v, float) and not math.isfinite(v):
        return str(v)
    try:
        return json.dumps(v)
    except (TypeError, ValueError):
        return repr(v)


def load(path: str | Path, controller_names: list[str] | Callable[[str], str | None] | None = None) -> Study:
    """Read and validate a study file.

    `controller_names` are the controllers ``cosim run`` knows, or a check of one controller spec returning
    what was expected when it is bad (``None``: good).
    """
    p = Path(path)
    src = str(p)
    return parse(checks.read_toml(p), src, p.parent, controller_names)


def parse(raw: dict, source: str, base: Path,
          controller_names: list[str] | Callable[[str], str | None] | None = None) -> Study:
    """Validate a parsed study file; relative scenario paths resolve against `base` (the file's folder)."""
    from cosim.scenario import builtin_scenarios
    from cosim.scenario import load as load_scenario

    r = _Reader(source)
    allowed = {"name", "description", "scenarios", "controllers", "seeds", "grid", "episode"}
    for k in raw:
        if k not in allowed:
            raise r.fail(k, raw[k], f"one of the fields {', '.join(sorted(allowed))}")
    name = raw.get("name", Path(source).stem)
    if not isinstance(name, str) or not name or "/" in name:
        raise r.fail("name", name, "a non-empty string without '/'")

    scen = raw.get("scenarios")
    expected = ("a non-empty list of built-in scenario names or scenario files (or tables "
                "{ scenario = NAME_OR_FILE, grid = { AXIS = [...] } })")
    if not isinstance(scen, list) or not scen or not all(
        (isinstance(s, str) and s) or isinstance(s, dict) for s in scen
    ):
        raise r.fail("scenarios", scen, expected)
    builtins = builtin_scenarios()
    files: dict[str, Path] = {}
    own_raw: dict[str, tuple[str, Any]] = {}
    for i, s in enumerate(scen):
        if isinstance(s, dict):
            for k in s:
                if k not in ("scenario", "grid"):
                    raise r.fail(f"scenarios[{i}].{k}", s[k], "only the fields scenario, grid")
            table = s
            s = table.get("scenario")
            if not isinstance(s, str) or not s:
                raise r.fail(f"scenarios[{i}].scenario", s, "a built-in scenario name or a scenario file")
            if not isinstance(table.get("grid", {}), dict):
                raise r.fail(f"scenarios[{i}].grid", table["grid"], "a table of axes")
            own = (f"scenarios[{i}].grid", table.get("grid", {}))
        else:
            own = None
        if s in builtins:
            f, n = builtins[s], s
        else:
            f = Path(s) if Path(s).is_absolute() else base / s
            if not f.is_file():
                raise r.fail(f"scenarios[{i}]", s, f"a built-in scenario ({', '.join(builtins)}) or a scenario file "
                             f"(looked for {f})")
            n = f.stem
        if n in files:
            raise r.fail(f"scenarios[{i}]", s, f"scenarios with distinct names ({n!r} twice)")
        try:
            load_scenario(f)
        except UserError as e:
            raise UserError(f"{source}: scenarios[{i}] = {_show(s)}: {e}") from None
        files[n] = f.resolve()
        if own is not None:
            own_raw[n] = own

    ctls = raw.get("controllers")
    if not isinstance(ctls, list) or not ctls or not all(isinstance(c, str) for c in ctls) or len(set(ctls)) < len(
        ctls
    ):
        raise r.fail("controllers", ctls, "a non-empty list of distinct controller names")
    if controller_names is not None:
        for i, c in enumerate(ctls):
            why = controller_names(c) if callable(controller_names) else (
                None if c in controller_names else f"one of {', '.join(controller_names)}")
            if why:
                raise r.fail(f"controllers[{i}]", c, why)

    seeds_raw = raw.get("seeds")
    if isinstance(seeds_raw, dict):
        for k in seeds_raw:
            if k not in ("first", "count"):
                raise r.fail(f"seeds.{k}", seeds_raw[k], "only the fields first, count")
        first = r.number("seeds.first", seeds_raw.get("first", 1), int, positive=False)
        count = r.number("seeds.count", seeds_raw.get("count"), int)
        seeds = tuple(range(first, first + count))
    elif isinstance(seeds_raw, list) and seeds_raw:
        seeds = tuple(r.number(f"seeds[{i}]", s, int, positive=False) for i, s in enumerate(seeds_raw))
        if len(set(seeds)) < len(seeds):
            raise r.fail("seeds", seeds_raw, "distinct seeds")
    else:
        raise r.fail("seeds", seeds_raw, "a table { first = 1, count = N } or a non-empty list of integers")
    bad = [s for s in seeds if not 0 <= s < 2**31]
    if bad:
        raise r.fail("seeds", bad[0], "seeds in [0, 2**31)")

    grid_raw = raw.get("grid", {})
    if not isinstance(grid_raw, dict):
        raise r.fail("grid", grid_raw, "a table of axes")
    grid = _grid(r, "grid", grid_raw)
    own_grid = {n: _grid(r, where, g) for n, (where, g) in own_raw.items()}
    for n, g in own_grid.items():
        both = {**grid, **g}
        if "demand_scale" in both and "demand_vph" in both:
            raise r.fail(f"{own_raw[n][0]}", own_raw[n][1], "either demand_scale or demand_vph, not both")

    ep_raw = raw.get("episode", {})
    if not isinstance(ep_raw, dict):
        raise r.fail("episode", ep_raw, "a table")
    for k in ep_raw:
        if k not in EPISODE_FIELDS:
            raise r.fail(f"episode.{k}", ep_raw[k], f"one of the fields {', '.join(sorted(EPISODE_FIELDS))}")
    d = EpisodeSettings()
    retries = ep_raw.get("retries", d.retries)
    if isinstance(retries, bool) or not isinstance(retries, int) or retries < 0:
        raise r.fail("episode.retries", retries, "a non-negative integer")
    all_steps = ep_raw.get("all_steps", d.all_steps)
    if not isinstance(all_steps, bool):
        raise r.fail("episode.all_steps", all_steps, "true or false")
    fallback = ep_raw.get("fallback", d.fallback)
    if fallback not in ("brake", "sumo"):
        raise r.fail("episode.fallback", fallback, '"brake" or "sumo"')
    episode = EpisodeSettings(
        deadline_ms=r.number("episode.deadline_ms", ep_raw.get("deadline_ms", d.deadline_ms), float),
        timeout_s=r.number("episode.timeout_s", ep_raw.get("timeout_s", d.timeout_s), float),
        retries=retries,
        steps=None if "steps" not in ep_raw else r.number("episode.steps", ep_raw["steps"], int),
        all_steps=all_steps,
        fallback=fallback,
        cpus=r.number("episode.cpus", ep_raw.get("cpus", d.cpus), float),
    )
    study = Study(name, source, tuple(files), tuple(ctls), seeds, grid, episode, files, own_grid)
    for c in study.cells():  # every variant must be a valid scenario
        derived_scenario(c, source)
    return study


def _grid(r: _Reader, where: str, grid_raw: dict) -> dict[str, tuple]:
    """The axes of a ``grid`` table (``where``: its place in the study file), each validated."""
    grid: dict[str, tuple] = {}
    for k, vs in grid_raw.items():
        if k not in AXES:
            raise r.fail(f"{where}.{k}", vs, f"a known axis ({', '.join(AXES)})")
        if not isinstance(vs, list) or not vs:
            raise r.fail(f"{where}.{k}", vs, "a non-empty list of values")
        if k == "plant":
            grid[k] = _plant_axis(r, vs, where)
            continue
        kind = int if k == "avs" else float
        vals = tuple(r.number(f"{where}.{k}[{i}]", v, kind) for i, v in enumerate(vs))
        if kind is float:
            vals = tuple(int(v) if k == "demand_vph" and v == int(v) else v for v in vals)
        if len(set(vals)) < len(vals):
            raise r.fail(f"{where}.{k}", vs, "distinct values")
        grid[k] = vals
    if "demand_scale" in grid and "demand_vph" in grid:
        raise r.fail(f"{where}.demand_vph", grid_raw["demand_vph"], "either demand_scale or demand_vph, not both")
    return grid


def _plant_axis(r: _Reader, vs: list, where: str = "grid") -> tuple[str, ...]:
    """The plant axis's values (:func:`plant_value`), each a table of known mismatch fields and numbers.

    The limits that depend on the vehicle and the run (steering offset, drag, delay) are the scenario's own
    checks, made on each derived scenario.
    """
    from cosim.core.mismatch import MISMATCH_FIELDS

    vals = []
    for i, t in enumerate(vs):
        at = f"{where}.plant[{i}]"
        if not isinstance(t, dict):
            raise r.fail(at, t, "a table of plant mismatch fields ({} for the nominal plant)")
        for f, v in t.items():
            if f not in MISMATCH_FIELDS:
                raise r.fail(f"{at}.{f}", v, f"one of the fields {', '.join(MISMATCH_FIELDS)}")
            if f == "delay_steps":
                r.number(f"{at}.{f}", v, int, positive=False)
                if v < 0:
                    raise r.fail(f"{at}.{f}", v, "a non-negative integer")
            elif f in ("throttle_gain", "steer_gain"):
                r.number(f"{at}.{f}", v, float)
            else:
                r.number(f"{at}.{f}", v, float, positive=False)
                if f == "drag" and v < 0:
                    raise r.fail(f"{at}.{f}", v, "a non-negative number [1/s]")
        vals.append(plant_value(t))
    if len(set(vals)) < len(vals):
        raise r.fail(f"{where}.plant", vs, "distinct tables")
    return tuple(vals)


def derived_scenario(cell: Cell, source: str = "") -> str:
    """The cell's scenario file as TOML text: the original's fields, the grid axes applied, paths absolute.

    Raises :class:`UserError` (naming the study file `source`) when an axis cannot apply to the scenario.
    """
    from cosim.scenario import parse as parse_scenario

    f = cell.source
    d = tomllib.loads(f.read_text(encoding="utf-8"))
    where = source or str(f)
    for k, v in cell.axes:
        flows = d.get("flow", [])
        total = sum(fl.get("vehs_per_hour", 0) for fl in flows)
        if k in ("demand_scale", "demand_vph") and (not flows or total <= 0):
            raise UserError(f"{where}: grid.{k} = {_num(v)}: expected scenarios with human flows ({f} has none)")
        if k == "demand_scale":
            d["flow"] = [{**fl, "vehs_per_hour": fl["vehs_per_hour"] * v} for fl in flows]
        elif k == "demand_vph":
            d["flow"] = [{**fl, "vehs_per_hour": round(v * fl["vehs_per_hour"] / total, 3)} for fl in flows]
        elif k == "avs":
            avs = d.get("av", [])
            if v > len(avs) and not all(a.get("goal") == "exit" for a in avs):
                raise UserError(f"{where}: grid.avs = {v}: expected at most {len(avs)} for {f} (more AVs need the "
                                f"goal \"exit\" of a road; its AVs have spots)")
            d["av"] = avs[:v] + [{"id": f"av{i}", "goal": "exit"} for i in range(len(avs), v)]
            ids = [a["id"] for a in d["av"]]
            if len(set(ids)) < len(ids):
                raise UserError(f"{where}: grid.avs = {v}: the added AV ids clash with {f}'s ({ids})")
        elif k == "plant":  # the whole [plant] table; an AV's own [av.plant] still overrides it
            d.pop("plant", None)
            if (t := plant_table(str(v))):
                d["plant"] = t
    if cell.axes:
        d["name"] = cell.variant
    if "route_files" in d:
        d["route_files"] = [str((f.parent / rf).resolve()) for rf in d["route_files"]]
    text = dump_toml(d)
    if tomllib.loads(text) != d:
        raise AssertionError(f"the TOML writer lost a field of {f}")
    parse_scenario(tomllib.loads(text), where)
    return text


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return repr(v) if math.isfinite(v) else ("nan" if v != v else ("inf" if v > 0 else "-inf"))
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(f"no TOML for {v!r}")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() and k.isascii() else json.dumps(k)


def dump_toml(d: dict) -> str:
    """TOML text of a scenario-like document: scalars and lists, tables, arrays of tables."""
    head, tables = [], []
    for k, v in d.items():
        if isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                tables.append(f"\n[[{_key(k)}]]")
                tables += [f"{_key(ik)} = {_toml_value(iv)}" for ik, iv in item.items()]
        elif isinstance(v, dict):
            tables.append(f"\n[{_key(k)}]")
            tables += [f"{_key(ik)} = {_toml_value(iv)}" for ik, iv in v.items()]
        else:
            head.append(f"{_key(k)} = {_toml_value(v)}")
    return "\n".join(head + tables) + "\n"
