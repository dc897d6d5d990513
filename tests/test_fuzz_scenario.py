"""Fuzz the TOML scenario loader: any document is a Scenario or a UserError naming the file and a field.

``parse`` is fuzzed with valid documents that have one field (at any depth) replaced, deleted or added;
``load`` with the same documents written as TOML text, with raw text edits and with arbitrary bytes.
"""

import copy
import math
import tempfile
from pathlib import Path

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

import networks
from cosim import scenario
from cosim.core.errors import UserError

FUZZ = settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
SOURCE = "fuzz/scenario.toml"
NETWORKS = networks.names()

RICH = {
    "name": "rich",
    "description": "every field set",
    "network": "parking-6x4",
    "seed": 7,
    "step_length": 0.1,
    "steps": 100,
    "av": [
        {"id": "av0", "goal": "B1", "start": {"x": 5.0, "y": 9.5, "h": 0.0, "speed": 1.0}},
        {"id": "av1", "goal": "T2", "start": "random"},
    ],
    "parked": [{"spot": "B0", "type": "car"}],
    "flow": [{"type": "car", "route": "east", "vehs_per_hour": 600, "begin": 0.0, "end": 100.0}],
    "vehicle": {"length": 4.5, "width": 1.8, "wheelbase": 2.7, "max_accel": 5.0, "max_steer": 0.7},
    "process_noise": [0.0, 0.0, 0.01, 0.01, 0.0],
}
_BUILTINS = [scenario.tomllib.loads(p.read_text()) for p in scenario.builtin_scenarios().values()]
# route_files are resolved against the scenario's own folder, which the fuzzed copies are not in.
BASES = [RICH] + [d for d in _BUILTINS if "route_files" not in d]

# Every value a TOML document can hold (datetimes included), sized so the test stays fast.
toml_leaf = (
    st.booleans()
    | st.integers()
    | st.integers(-(2**63), 2**63 - 1)
    | st.sampled_from([0, -1, 10**400, -(10**400), 2**64])
    | st.floats()
    | st.sampled_from([math.nan, math.inf, -math.inf, 0.0, -0.0, 1e308, 5e-324])
    | st.text(max_size=20)
    | st.sampled_from(["", "random", "exit", "a/b", "*", "x" * 10_000])
    | st.datetimes()
    | st.dates()
    | st.times()
)
toml_value = st.recursive(
    toml_leaf,
    lambda kids: st.lists(kids, max_size=5) | st.dictionaries(st.text(max_size=8), kids, max_size=5),
    max_leaves=20,
)


def _paths(obj, prefix=()):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield (*prefix, k)
            yield from _paths(v, (*prefix, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            yield (*prefix, i)
            yield from _paths(v, (*prefix, i))


def _containers(obj, prefix=()):
    if isinstance(obj, dict):
        yield prefix
    if isinstance(obj, dict | list):
        for k, v in obj.items() if isinstance(obj, dict) else enumerate(obj):
            yield from _containers(v, (*prefix, k))


def _at(tree, path):
    for p in path:
        tree = tree[p]
    return tree


@st.composite
def mutated_document(draw):
    """(document, path of the mutated field): one field replaced, deleted, or an unknown one added."""
    doc = copy.deepcopy(draw(st.sampled_from(BASES)))
    how = draw(st.sampled_from(["replace", "delete", "add"]))
    if how == "add":
        path = draw(st.sampled_from(list(_containers(doc))))
        key = draw(st.text(min_size=1, max_size=8))
        _at(doc, path)[key] = draw(toml_value)
        return doc, (*path, key)
    path = draw(st.sampled_from(list(_paths(doc))))
    parent = _at(doc, path[:-1])
    if how == "delete":
        del parent[path[-1]]
    else:
        parent[path[-1]] = draw(toml_value)
    return doc, path


def check(fn, source, path=()):
    """Run the loader; a UserError must start with the source and name every key on the mutated path."""
    try:
        s = fn()
    except UserError as e:
        msg = str(e)
        assert msg.startswith(f"{source}: "), msg
        assert "field" in msg or "[vehicle]" in msg or "TOML" in msg or "cannot read" in msg, msg
        for key in path:
            if isinstance(key, str):
                assert key in msg, (key, msg)
        return None
    assert isinstance(s, scenario.Scenario)
    assert s.avs and s.step_length > 0 and s.steps > 0 and s.seed >= 0
    assert all(math.isfinite(v) and v >= 0 for v in s.process_noise)
    for f in s.flows:
        assert all(math.isfinite(v) for v in (f.vehs_per_hour, f.begin, f.end))
    return s


def test_bases_are_valid():
    for doc in BASES:
        assert check(lambda doc=doc: scenario.parse(copy.deepcopy(doc), SOURCE, NETWORKS), SOURCE)


@FUZZ
@given(case=mutated_document())
def test_parse_mutated_field(case):
    doc, path = case
    check(lambda: scenario.parse(doc, SOURCE, NETWORKS), SOURCE, path)


@settings(FUZZ, max_examples=80)
@given(doc=st.dictionaries(st.text(max_size=12), toml_value, max_size=8))
def test_parse_arbitrary_table(doc):
    check(lambda: scenario.parse(doc, SOURCE, NETWORKS), SOURCE)


# --- load(): TOML text on disk ------------------------------------------------------------------------


def to_toml(value) -> str:
    """A TOML expression for ``value`` (inline tables and arrays; good enough to round-trip)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, list):
        return "[" + ", ".join(to_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_string(k)} = {to_toml(v)}" for k, v in value.items()) + "}"
    return value.isoformat()  # date, time, datetime


def document(doc: dict) -> str:
    return "".join(f"{_string(k)} = {to_toml(v)}\n" for k, v in doc.items())


def _string(s: str) -> str:
    """A TOML basic string: printable ASCII as is, everything else as a \\U escape."""
    return '"' + "".join(c if " " <= c <= "~" and c not in '"\\' else f"\\U{ord(c):08X}" for c in s) + '"'


@pytest.fixture(scope="module")
def tmpdir_path():
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


def _load_text(path: Path, data: bytes | str, key=()):
    path.write_bytes(data if isinstance(data, bytes) else data.encode("utf-8", "surrogatepass"))
    return check(lambda: scenario.load(path, NETWORKS), str(path), key)


@FUZZ
@given(case=mutated_document())
def test_load_mutated_document(tmpdir_path, case):
    doc, path = case
    text = document(doc)
    _load_text(tmpdir_path / "mutated.toml", text, path)


@FUZZ
@given(data=st.data())
def test_load_text_edits(tmpdir_path, data):
    """Raw edits of a valid file: characters inserted, deleted or the file cut short."""
    text = document(data.draw(st.sampled_from(BASES)))
    for _ in range(data.draw(st.integers(1, 3))):
        i = data.draw(st.integers(0, len(text)))
        j = data.draw(st.integers(i, min(len(text), i + 5)))
        text = (
            text[:i]
            + data.draw(st.text(max_size=5) | st.sampled_from(["[", "]", "{", '"', "=", "\n", "[[av]]"]))
            + text[j:]
        )
    _load_text(tmpdir_path / "edited.toml", text)


@FUZZ
@given(data=st.binary(max_size=256))
def test_load_arbitrary_bytes(tmpdir_path, data):
    _load_text(tmpdir_path / "bytes.toml", data)


@pytest.mark.parametrize(
    "text",
    [
        "a = " + "[" * 10_000 + "]" * 10_000,  # nesting beyond the recursion limit
        "a = " + "{b = " * 10_000 + "1" + "}" * 10_000,
        "\ufeffnetwork = 1",
        "network = 'x'\n" * 2,  # duplicate key
    ],
    ids=["deep-array", "deep-table", "bom", "duplicate"],
)
def test_load_pathological(tmpdir_path, text):
    _load_text(tmpdir_path / "patho.toml", text)


def test_load_bad_utf8_and_directory(tmpdir_path):
    _load_text(tmpdir_path / "latin1.toml", b'network = "caf\xe9"\n')
    with pytest.raises(UserError):
        scenario.load(tmpdir_path)  # a directory is neither a file nor a built-in


@pytest.mark.parametrize(
    "path",
    [
        ("step_length",),
        ("steps",),
        ("seed",),
        ("av", 0, "start", "x"),
        ("av", 0, "start", "speed"),
        ("flow", 0, "vehs_per_hour"),
        ("flow", 0, "end"),
        ("vehicle", "length"),
        ("vehicle", "max_steer"),
        ("process_noise", 2),
    ],
)
@pytest.mark.parametrize("value", [10**400, -(10**400), math.inf, math.nan], ids=["huge", "-huge", "inf", "nan"])
def test_numbers_out_of_float_range(path, value):
    doc = copy.deepcopy(RICH)
    _at(doc, path[:-1])[path[-1]] = value
    check(lambda: scenario.parse(doc, SOURCE, NETWORKS), SOURCE, path)


@pytest.mark.parametrize("value", ["a\x00b", "", "x" * 10_000, "/" + "a/" * 3000, 5, ["nested"], "missing.rou.xml"])
def test_route_files_that_are_no_file(value):
    doc = copy.deepcopy(RICH)
    doc["route_files"] = [value]
    check(lambda: scenario.parse(doc, SOURCE, NETWORKS), SOURCE, ("route_files",))


@settings(FUZZ, max_examples=60)
@given(value=toml_value)
def test_route_files_fuzzed(value):
    doc = copy.deepcopy(RICH)
    doc["route_files"] = value
    check(lambda: scenario.parse(doc, SOURCE, NETWORKS), SOURCE, ("route_files",))


# --- cosim run: valid-looking scenario files run, or exit 2 with one line -------------------------------

_NETS = {name: networks.get(name) for name in NETWORKS}
_SPOTS = {n: [s.id for s in net.lot.spots] if net.lot else [r.spot.id for r in net.roadside]
          for n, net in _NETS.items()}


@st.composite
def plausible_scenario(draw):
    """A scenario that looks right: the network's own spots, routes and types, numbers near the valid range."""
    name = draw(st.sampled_from(NETWORKS))
    net = _NETS[name]
    lot = net.kind == "lot"
    spots = _SPOTS[name] or ["P0"]
    doc = {"network": name, "seed": draw(st.sampled_from([0, 1, 7, -1, 2**31 - 1, 2**31])),
           "step_length": draw(st.sampled_from([0.1, 0.05, 0.5, 1.0, 2.0, 0.0]))}
    avs = []
    for i in range(draw(st.integers(1, 3))):
        a = {"id": draw(st.sampled_from([f"av{i}", f"av{i}", "av0", "a b"])),
             "goal": draw(st.sampled_from(spots)) if lot else draw(st.sampled_from(["exit", "exit", spots[0]]))}
        if draw(st.booleans()):
            x0, y0, x1, y1 = net.boundary.bounds
            a["start"] = {"x": draw(st.floats(x0 - 5, x1 + 5)), "y": draw(st.floats(y0 - 5, y1 + 5)),
                          "h": draw(st.floats(-4, 4)), "speed": draw(st.sampled_from([0.0, 1.0, -1.0]))}
        avs.append(a)
    doc["av"] = avs
    parked = [{"spot": draw(st.sampled_from(spots)), "type": draw(st.sampled_from(["car", "car", "truck", "bicycle"]))}
              for _ in range(draw(st.integers(0, 2)))]
    if parked:
        doc["parked"] = parked
    routes = [*net.flows_from_to, "nowhere"]
    flows = [{"type": draw(st.sampled_from(["car", "truck", "motorcycle"])), "route": draw(st.sampled_from(routes)),
              "vehs_per_hour": draw(st.sampled_from([100.0, 2000.0, 1e6, 0.0])),
              "begin": draw(st.sampled_from([0.0, 5.0])), "end": draw(st.sampled_from([100.0, 3.0, 0.0]))}
             for _ in range(draw(st.integers(0, 2)))]
    if flows:
        doc["flow"] = flows
    return doc


@pytest.mark.slow
@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc=plausible_scenario())
def test_plausible_scenario_files_run_or_exit_2(tmpdir_path, doc):
    """Through ``cosim run`` (SUMO's own driver, 3 steps): exit 0 with a finished summary, or exit 2 with one
    line naming the file; never a traceback, never another exit code."""
    import contextlib
    import io
    import json
    import uuid

    from cosim import cli

    f = tmpdir_path / f"plausible-{uuid.uuid4().hex[:8]}.toml"
    f.write_text("".join(f"{_string(k)} = {to_toml(v)}\n" for k, v in doc.items() if not isinstance(v, list))
                 + "".join(f"[[{k}]]\n" + "".join(f"{_string(kk)} = {to_toml(vv)}\n" for kk, vv in t.items())
                           for k, v in doc.items() if isinstance(v, list) for t in v))
    out = tmpdir_path / f"out-{f.stem}"
    err = io.StringIO()
    with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
        code = cli.main(["run", str(f), "--controller", "sumo", "--steps", "3", "--out", str(out)])
    text = err.getvalue()
    event(f"exit {code}")
    assert "Traceback" not in text and "internal error" not in text, text
    if code == 0:
        assert json.loads((out / "summary.json").read_text())["status"] == "finished"
    else:
        assert code == 2, (code, text, f.read_text())
        errors = [line for line in text.splitlines() if line.startswith("cosim: error: ")]
        assert len(errors) == 1 and str(f) in errors[0], text
