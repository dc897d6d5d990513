"""cosim render / export and the run picture, on the files of real runs (issue 21)."""

import csv
import json
import math
import shutil
import subprocess
import sys

import numpy as np
import pytest

from cosim.cli import build_parser
from cosim.cli import main as cosim_main
from cosim.core import frames
from networks.vtypes import AV_PARAMS, HUMAN_TYPES

pytestmark = pytest.mark.slow

STEPS = 60
DT = 0.1


def cosim(*argv, timeout=300):
    r = subprocess.run([sys.executable, "-m", "cosim", *map(str, argv)], capture_output=True, text=True,
                       timeout=timeout)  # fmt: skip
    return r


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    out = tmp_path_factory.mktemp("viz") / "run"
    r = cosim("run", "parking-6x4", "--controller", "reference", "--steps", STEPS, "--out", out,
              "--deadline-ms", 3000)  # fmt: skip
    assert r.returncode == 0, r.stderr
    return out


@pytest.fixture(scope="module")
def contact_dir(tmp_path_factory):
    """An AV started 3 cm clear of a parked car, reversing into it: a contact at step 1, and reverse driving."""
    d = tmp_path_factory.mktemp("contact")
    scen = d / "contact.toml"
    scen.write_text(
        'name = "contact"\ndescription = "an AV against a parked car"\nnetwork = "parking-6x4"\nseed = 1\n'
        "step_length = 0.1\nsteps = 30\n\n"
        '[[av]]\nid = "av0"\ngoal = "B2"\nstart = { x = 7.5, y = 7.28, h = 1.5707963, speed = -1.5 }\n\n'
        '[[parked]]\nspot = "B0"\n'
    )
    r = cosim("run", scen, "--controller", "reference", "--out", d / "run", "--deadline-ms", 3000)
    assert r.returncode == 0, r.stderr
    return d / "run"


def csv_rows(run_dir):
    with open(run_dir / "trajectories.csv", newline="") as f:
        return list(csv.DictReader(f))


FLOATS = ("t", "x", "y", "vx", "vy", "h", "speed")


# --- the picture ------------------------------------------------------------------------------------------


def test_run_draws_the_footprint_picture(run_dir):
    png = run_dir / "trajectories.png"
    assert png.is_file() and png.stat().st_size > 10_000
    from cosim.viz import plot

    run = plot.load(run_dir)
    fig, art = plot.run_figure(run, *plot.network_geometry(run.network, run.source))
    # one footprint collection per AV (forward) plus one (reverse), parked cars drawn to scale
    assert len(art["av_footprints"]) == 2 and len(art["reverse_footprints"]) == 2
    parked = art["parked"][0].get_paths()
    assert len(parked) == 2
    ext = parked[0].vertices[:4]
    sides = sorted({round(float(np.hypot(*(ext[i] - ext[(i + 1) % 4]))), 3) for i in range(4)})
    assert sides == [HUMAN_TYPES["car"].width, HUMAN_TYPES["car"].length]
    legend = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    summary = json.loads((run_dir / "summary.json").read_text())
    for av in summary["avs"]:
        line = next(t for t in legend if t.startswith(av["id"]))
        assert av["goal"] in line and ("reached" in line)


def test_picture_of_a_sumo_network_spans_all_of_it(tmp_path):
    """A junction scene's picture draws every lane and junction of the .net.xml, not only the AV's route."""
    from cosim.viz import plot

    out = tmp_path / "run"
    r = cosim("run", "unmarked-crossroads", "--controller", "sumo", "--steps", 20, "--out", out)
    assert r.returncode == 0, r.stderr
    assert (out / "trajectories.png").is_file()
    run = plot.load(out)
    boundary, spots, segments, background = plot.network_geometry(run.network, run.source)
    assert len(background) > len(segments)  # every lane of every edge and the junction, the route's few segments
    fig, _ = plot.run_figure(run, boundary, spots, segments, background)
    ax = fig.axes[0]
    (x0, x1), (y0, y1) = ax.get_xlim(), ax.get_ylim()
    bx0, by0, bx1, by1 = plot._bounds(background)
    assert x0 <= bx0 and x1 >= bx1 and y0 <= by0 and y1 >= by1
    rx0, ry0, rx1, ry1 = boundary.bounds
    assert (bx1 - bx0) * (by1 - by0) > 1.5 * (rx1 - rx0) * (ry1 - ry0)  # the net is more than the route


def test_no_plot_skips_the_picture_and_cosim_plot_draws_it_later(tmp_path):
    out = tmp_path / "run"
    r = cosim("run", "parking-6x4", "--controller", "reference", "--steps", 20, "--out", out, "--no-plot")
    assert r.returncode == 0, r.stderr
    assert (out / "summary.json").is_file() and not (out / "trajectories.png").exists()
    r = cosim("plot", out)
    assert r.returncode == 0, r.stderr
    png = out / "trajectories.png"
    assert png.stat().st_size > 10_000
    again = cosim("plot", out)  # never overwritten unasked
    assert again.returncode == 2 and again.stderr.count("\n") == 1 and "--force" in again.stderr
    assert "Traceback" not in again.stderr
    assert cosim("plot", out, "--force").returncode == 0
    bad = cosim("plot", out, "--out", tmp_path / "pic.jpg")
    assert bad.returncode == 2 and ".png" in bad.stderr


def test_picture_marks_a_known_contact_and_reverse_driving(contact_dir):
    from cosim.viz import plot

    events = [json.loads(line) for line in (contact_dir / "events.jsonl").read_text().splitlines()]
    contacts = [e for e in events if e["event"] == "collision"]
    assert contacts and contacts[0]["other"] == "parked_B0"
    run = plot.load(contact_dir)
    fig, art = plot.run_figure(run, *plot.network_geometry(run.network, run.source))
    (marker,) = art["collision"]
    assert marker.get_gid() == "collision"
    rows = {(int(r["step"]), r["id"]): r for r in csv_rows(contact_dir)}
    expected = [(float(rows[e["step"], e["av"]]["x"]), float(rows[e["step"], e["av"]]["y"])) for e in contacts]
    assert np.allclose(marker.get_offsets(), expected)
    # both footprints of each contact outlined: the AV's and the parked car's
    assert len(art["collision_footprints"][0].get_paths()) == 2 * len(contacts)
    legend = " ".join(t.get_text() for t in fig.axes[0].get_legend().get_texts())
    assert "1 contact" in legend and "collision (1)" in legend
    # the AV starts backing up: its first footprint is drawn as a reverse one
    av = [r for r in csv_rows(contact_dir) if r["id"] == "av0"]
    h, vx, vy = (float(av[0][k]) for k in ("h", "vx", "vy"))
    assert vx * math.cos(h) + vy * math.sin(h) < 0
    rev = art["reverse_footprints"][0].get_paths()
    assert len(rev) >= 1
    assert np.allclose(rev[0].vertices[:4].mean(axis=0), (float(av[0]["x"]), float(av[0]["y"])))
    # the fallback marker stays away: this run had none
    assert not art["fallback"]


# --- render -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("name", "fps"), [("run.mp4", 10), ("run.gif", 4)])
def test_render_frame_count_matches_steps_and_fps(run_dir, tmp_path, name, fps):
    out = tmp_path / name
    r = cosim("render", run_dir, "--out", out, "--fps", fps)
    assert r.returncode == 0, r.stderr
    import imageio.v3 as iio

    n = sum(1 for _ in iio.imiter(out))
    assert n == round(STEPS * DT * fps)
    first = iio.imread(out, index=0)
    assert first.shape[1] == 960 and first.std() > 0  # something drawn


def test_render_follow_and_plan_line(run_dir, tmp_path):
    from cosim.viz import render

    out = render.render(run_dir, tmp_path / "f.gif", fps=2, follow="av1", progress=False)
    assert out.frames == round(STEPS * DT * 2)
    # the 21 m lot is narrower than the 40 m view: the view stays on the lot's middle
    frames = render._Frames(*_frames_args(run_dir, render, follow="av1"))
    frames.draw(10)
    x0, x1 = frames.ax.get_xlim()
    assert math.isclose((x0 + x1) / 2, 10.5, abs_tol=1e-6)
    frames.close()


def test_follow_view_centres_on_the_av_within_the_network():
    from cosim.viz.render import _clamp

    assert _clamp(500.0, -2.0, 1002.0, 40.0) == 500.0  # along a road: on the AV
    assert _clamp(5.0, -2.0, 1002.0, 40.0) == 18.0  # at its start: the view starts at the road's start
    assert _clamp(1000.0, -2.0, 1002.0, 40.0) == 982.0
    assert _clamp(3.0, -8.0, 8.0, 24.0) == 0.0  # across it (narrower than the view): the road's middle


def _frames_args(run_dir, render, follow=None, plans=None):
    from cosim.viz import plot

    run = plot.load(run_dir)
    plans = render.plans(run_dir) if plans is None else plans
    boundary, spots, segments, background = plot.network_geometry(run.network, run.source)
    return (run, boundary, spots, segments, follow, plans, background)


def test_render_draws_a_shared_plan_ahead_of_the_av(run_dir):
    """A plan recorded with a command is drawn from the AV's centre through the plan's poses."""
    from cosim.viz import render

    plan = ((10.0, 9.0, 0.0), (11.0, 9.5, 0.0), (12.0, 10.0, 0.0))
    frames = render._Frames(*_frames_args(run_dir, render, plans={"av0": [(5, plan, 0.5)]}))
    frames.draw(int(np.searchsorted(frames.steps, 5)))
    (seg,) = frames.plan_lines.get_segments()
    row = next(r for r in csv_rows(run_dir) if r["id"] == "av0" and int(r["step"]) == 5)
    assert np.allclose(seg[0], (float(row["x"]), float(row["y"])))
    assert np.allclose(seg[1:], np.array(plan)[:, :2])
    frames.draw(int(np.searchsorted(frames.steps, 9)))  # a plan older than one step is not shown
    assert not frames.plan_lines.get_segments()
    frames.close()


# --- export -----------------------------------------------------------------------------------------------


def test_parquet_reads_back_equal_to_the_csv(run_dir, tmp_path):
    import pyarrow.parquet as pq

    out = tmp_path / "run.parquet"
    assert cosim_main(["export", str(run_dir), "--format", "parquet", "--out", str(out)]) == 0
    table = pq.read_table(out)
    rows = csv_rows(run_dir)
    assert table.num_rows == len(rows)
    assert str(table.schema.field("step").type) == "int64" and str(table.schema.field("x").type) == "double"
    got = table.to_pylist()
    for r, g in zip(rows, got, strict=True):
        assert g["step"] == int(r["step"]) and g["id"] == r["id"] and g["kind"] == r["kind"]
        assert all(g[k] == float(r[k]) for k in FLOATS)
    meta = table.schema.metadata
    assert json.loads(meta[b"cosim.config"]) == json.loads((run_dir / "config.json").read_text())
    assert json.loads(meta[b"cosim.summary"]) == json.loads((run_dir / "summary.json").read_text())


def test_fcd_parses_with_sumolib_and_gives_the_recorded_states(run_dir, tmp_path):
    import sumolib

    out = tmp_path / "run.fcd.xml"
    assert cosim_main(["export", str(run_dir), "--format", "fcd", "--out", str(out)]) == 0
    got = []
    for ts, v in sumolib.xml.parse_fast_nested(
        str(out), "timestep", ["time"], "vehicle", ["id", "x", "y", "angle", "type", "speed", "pos", "lane", "slope"]
    ):
        got.append((float(ts.time), v))
    rows = csv_rows(run_dir)
    assert len(got) == len(rows)
    lengths = {"av": AV_PARAMS.length, "parked_car": HUMAN_TYPES["car"].length}
    for r, (t, v) in zip(rows, got, strict=True):
        assert v.id == r["id"] and t == pytest.approx(float(r["t"]), abs=1e-9)
        assert v.type == ("av" if r["kind"] == "av" else "parked_car")
        x, y, h = frames.sumo_to_centre(float(v.x), float(v.y), float(v.angle), lengths[v.type])
        assert (x, y) == pytest.approx((float(r["x"]), float(r["y"])), abs=2e-6)
        assert abs(frames.wrap(h - float(r["h"]))) < 1e-6
        assert float(v.speed) == pytest.approx(float(r["speed"]), abs=1e-9)
    # SUMO's own reader of trajectories takes it too
    parsed = list(sumolib.output.parse(str(out), "timestep"))
    assert len(parsed) == STEPS


def test_tracks_read_back_equal_to_the_csv(run_dir, tmp_path):
    out = tmp_path / "tracks.csv"
    assert cosim_main(["export", str(run_dir), "--format", "tracks", "--out", str(out)]) == 0
    with open(out, newline="") as f:
        reader = csv.DictReader(f)
        assert tuple(reader.fieldnames) == ("track_id", "frame_id", "timestamp_ms", "agent_type", "x", "y", "vx",
                                            "vy", "psi_rad", "length", "width")  # fmt: skip
        tracks = list(reader)
    rows = csv_rows(run_dir)
    ids = {vid: i + 1 for i, vid in enumerate(dict.fromkeys(r["id"] for r in rows))}
    assert len(tracks) == len(rows)
    for r, g in zip(rows, tracks, strict=True):
        assert int(g["track_id"]) == ids[r["id"]] and int(g["frame_id"]) == int(r["step"])
        assert int(g["timestamp_ms"]) == round(float(r["t"]) * 1000)
        assert g["agent_type"] == ("av" if r["kind"] == "av" else "car")
        for a, b in (("x", "x"), ("y", "y"), ("vx", "vx"), ("vy", "vy"), ("psi_rad", "h")):
            assert float(g[a]) == float(r[b])
        assert (float(g["length"]), float(g["width"])) == (4.5, 1.8)


# --- bad arguments and the sumo-gui replay ------------------------------------------------------------------


def test_bad_arguments_get_one_line_and_exit_2(run_dir, tmp_path, capsys):
    (tmp_path / "taken.csv").write_text("x")
    cases = [
        (["export", str(tmp_path / "nope"), "--format", "fcd", "--out", str(tmp_path / "a.xml")], "no such run"),
        (["export", str(run_dir), "--format", "xml", "--out", str(tmp_path / "a.xml")], "--format 'xml'"),
        (["export", str(run_dir), "--format", "tracks", "--out", str(tmp_path / "taken.csv")], "--force"),
        (["export", str(run_dir), "--format", "fcd", "--out", str(run_dir / "config.json" / "a.xml")], "cannot write"),
        (["render", str(run_dir), "--out", str(tmp_path / "a.avi")], ".mp4 or .gif"),
        (["render", str(run_dir), "--out", str(tmp_path / "no" / "a.mp4")], "cannot write"),
        (["render", str(run_dir), "--out", str(tmp_path / "a.gif"), "--fps", "0"], "--fps"),
        (["render", str(run_dir), "--out", str(tmp_path / "a.gif"), "--follow", "av9"], "--follow"),
        (["render", str(tmp_path), "--out", str(tmp_path / "a.gif")], "no config.json"),
    ]
    for argv, what in cases:
        assert cosim_main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and what in err and "Traceback" not in err, (argv, err)
    assert (tmp_path / "taken.csv").read_text() == "x"  # not overwritten
    assert not (tmp_path / "a.gif").exists()


def test_existing_output_is_replaced_with_force(run_dir, tmp_path):
    out = tmp_path / "tracks.csv"
    out.write_text("old")
    assert cosim_main(["export", str(run_dir), "--format", "tracks", "--out", str(out), "--force"]) == 0
    assert out.read_text().startswith("track_id,")


def test_replay_gui_flag_reaches_the_run(monkeypatch, run_dir, tmp_path):
    """``cosim replay --gui`` hands ``gui=True`` to the run (which starts sumo-gui through TraCI)."""
    import cosim.run.session as session

    seen = []
    monkeypatch.setattr(session, "main", lambda cfg: seen.append(cfg) or 0)
    args = build_parser().parse_args(["replay", str(run_dir), "--out", str(tmp_path / "r"), "--gui"])
    assert args.func(args) == 0
    assert seen[0].gui is True and seen[0].replay_from == run_dir
    args = build_parser().parse_args(["replay", str(run_dir), "--out", str(tmp_path / "r")])
    args.func(args)
    assert seen[1].gui is False


@pytest.mark.skipif(shutil.which("xvfb-run") is None, reason="needs xvfb-run (apt-get install xvfb) for sumo-gui")
def test_replay_in_sumo_gui_under_xvfb(contact_dir, tmp_path):
    """The real thing: sumo-gui through TraCI on a virtual display replays the run to the same trajectories."""
    out = tmp_path / "gui"
    r = subprocess.run(["xvfb-run", "-a", sys.executable, "-m", "cosim", "replay", str(contact_dir), "--out", str(out),
                        "--gui"], capture_output=True, text=True, timeout=300)  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert json.loads((out / "config.json").read_text())["gui"] is True
    assert (out / "trajectories.csv").read_bytes() == (contact_dir / "trajectories.csv").read_bytes()
