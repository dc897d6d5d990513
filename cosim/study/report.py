"""``cosim report DIR``: markdown tables per cell and plots of a study folder.

The tables come from ``episodes.parquet``; they are printed and written to ``DIR/report.md``, the plots beside.
``--complete`` keeps only the seeds every cell has finished (:func:`complete_seeds`): a study stopped early or
still running then compares the same starts in every cell.
"""

from __future__ import annotations

import math
from pathlib import Path
from statistics import median

from cosim.core.errors import UserError
from cosim.study import results

Z95 = 1.959963984540054
"""Two-sided 95 % normal quantile."""


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a success share k / n (95 % by default); (0, 1) for n = 0."""
    if n == 0:
        return 0.0, 1.0
    p = k / n
    d = 1 + z * z / n
    mid = (p + z * z / (2 * n)) / d
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    # exact at the ends (k = 0 or n), where rounding would put the bound a hair inside [0, 1] past p
    lo = 0.0 if k == 0 else max(0.0, min(p, mid - half))
    hi = 1.0 if k == n else min(1.0, max(p, mid + half))
    return lo, hi


def _med(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(median(xs)) if xs else None


def _min(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return min(xs) if xs else None


def _mean(xs: list) -> float | None:
    xs = [x for x in xs if x is not None]
    return sum(xs) / len(xs) if xs else None


def contact_sums(rows: list[dict]) -> dict[str, int]:
    """The AVs' contacts of ``rows`` summed by kind (:data:`~cosim.study.results.CONTACT_KINDS`)."""
    return {k: sum(r.get(f"contacts_{k}") or 0 for r in rows) for k in results.CONTACT_KINDS}


def cells(rows: list[dict]) -> list[dict]:
    """Aggregate the table's rows per cell (in table order): episodes, failures, per-AV success, latency."""
    order: dict[str, list[dict]] = {}
    for r in rows:
        order.setdefault(r["cell"], []).append(r)
    out = []
    for cell, rs in order.items():
        ok = [r for r in rs if r["status"] == "ok"]
        eps_ok = sorted({r["seed"] for r in ok})
        eps_failed = sorted({r["seed"] for r in rs if r["status"] == "failed"})
        per_av = {}
        for av in dict.fromkeys(r["av"] for r in rs):
            a = [r for r in ok if r["av"] == av]
            k = sum(1 for r in a if r["reached"])
            per_av[av] = {
                "n": len(a), "reached": k, "success": k / len(a) if a else None, "ci95": wilson(k, len(a)),
                "time_to_goal_s": _med([r["time_to_goal_s"] for r in a if r["reached"]]),
                "decision_p50_ms": _med([r["decision_p50_ms"] for r in a]),
                "decision_p99_ms": _med([r["decision_p99_ms"] for r in a]),
                "decision_p99_max_ms": max((r["decision_p99_ms"] for r in a if r["decision_p99_ms"] is not None),
                                           default=None),
            }
        by_ep: dict[int, list[dict]] = {}
        for r in ok:
            by_ep.setdefault(r["seed"], []).append(r)
        coll = sum(1 for e in by_ep.values() if (e[0]["episode_collisions"] or 0) > 0)
        road = [r for r in ok if (r.get("segments_total") or 0) > 0]
        paired = [(r["av_speed_mps"], r["human_speed_mps"]) for r in road
                  if r.get("av_speed_mps") is not None and r.get("human_speed_mps") is not None]
        first = rs[0]
        out.append({
            "cell": cell, "scenario": first["scenario"], "controller": first["controller"],
            "axes": {k: first.get(k) for k in ("demand_scale", "demand_vph", "avs", "plant")
                     if first.get(k) is not None},
            "episodes": len(eps_ok), "failed": len(eps_failed), "failed_seeds": eps_failed,
            "collision_episodes": coll, "collision_ci95": wilson(coll, len(by_ep)),
            "all_reached": sum(1 for e in by_ep.values() if all(r["reached"] for r in e)),
            "time_to_goal_s": _med([r["time_to_goal_s"] for r in ok if r["reached"]]),
            "times_to_goal_s": [r["time_to_goal_s"] for r in ok if r["reached"]],
            "decision_p99s_ms": [r["decision_p99_ms"] for r in ok if r["decision_p99_ms"] is not None],
            "fallback_steps": sum(e[0]["episode_fallback_steps"] or 0 for e in by_ep.values()),
            "per_av": per_av,
            "road": None if not road else {
                "all_segments_share": sum(1 for r in road if r["segments_completed"] == r["segments_total"])
                / len(road),
                "speed_ratio": (sum(a for a, _ in paired) / sum(h for _, h in paired)) if paired else None,
                "hard_brakes_per_episode": _mean([sum(r.get("human_hard_brakes") or 0 for r in e)
                                                  for e in by_ep.values()]),
                "median_min_ttc_s": _med([r.get("min_ttc_s") for r in road]),
                "median_min_lateral_clearance_m": _med([r.get("min_lateral_clearance_m") for r in road]),
                "min_ttc_s": _min([r.get("min_ttc_s") for r in road]),
                "min_lateral_clearance_m": _min([r.get("min_lateral_clearance_m") for r in road]),
                "av_speed_mps": _mean([r.get("av_speed_mps") for r in road]),
                "human_speed_mps": _mean([r.get("human_speed_mps") for r in road]),
                "contacts": contact_sums(road),
                "contact_episodes": len({r["seed"] for r in road
                                         if any(r.get(f"contacts_{k}") for k in results.CONTACT_KINDS)}),
            },
        })
    return out


BASELINE = "sumo"
"""The controller whose cells are the humans' junction delay baseline (SUMO's own driver in the AV's place)."""
TIME_RATIO_TARGET = 1.5
"""The AV's time through a junction over the median human's on the same movement that the target allows."""


def _jkey(j: dict) -> tuple:
    """A junction segment across runs and AVs: the junction and the edges it joins (segment indices differ)."""
    return j.get("junction"), j.get("from"), j.get("to")


def _episodes(rows: list[dict]) -> dict[tuple[str, int], list[dict]]:
    """(cell, seed) → the ok rows of that episode (one per AV), in table order."""
    out: dict[tuple[str, int], list[dict]] = {}
    for r in rows:
        if r["status"] == "ok":
            out.setdefault((r["cell"], r["seed"]), []).append(r)
    return out


def human_medians(rows: list[dict]) -> dict[tuple, float]:
    """(variant, junction, movement) → the humans' median time through [s], pooled over the variant's episodes.

    Pooled over every ok episode of every controller of the scenario variant: the median of each episode's
    per-movement median (``episode_junctions``).
    """
    pooled: dict[tuple, list[float]] = {}
    for ep in _episodes(rows).values():
        for j in ep[0].get("episode_junctions") or []:
            for m in j.get("human_time_by_movement") or []:
                if m.get("time_s") is not None:
                    pooled.setdefault((ep[0]["variant"], _jkey(j), m["movement"]), []).append(m["time_s"])
    return {k: float(median(v)) for k, v in pooled.items()}


def delay_pairs(rows: list[dict], baseline: str = BASELINE) -> dict[str, list[float]]:
    """Cell → the humans' mean time through each junction over that in the baseline's episode.

    Pairs each ok episode of a cell with the ok episode of the cell with the same scenario variant, the
    baseline controller and the same seed; one ratio per junction segment both episodes measured. Cells of
    the baseline, and cells without one, get no entry.
    """
    eps = _episodes(rows)
    base = {(ep[0]["variant"], seed): ep[0] for (_, seed), ep in eps.items() if ep[0]["controller"] == baseline}
    out: dict[str, list[float]] = {}
    for (cell, seed), ep in eps.items():
        r = ep[0]
        b = base.get((r["variant"], seed))
        if r["controller"] == baseline or b is None:
            continue
        theirs = {_jkey(j): j.get("human_time_mean_s") for j in b.get("episode_junctions") or []}
        ratios = out.setdefault(cell, [])
        for j in r.get("episode_junctions") or []:
            mine, ref = j.get("human_time_mean_s"), theirs.get(_jkey(j))
            if mine and ref:
                ratios.append(mine / ref)
    return out


def junction_cells(rows: list[dict], baseline: str = BASELINE) -> list[dict]:
    """Per cell with junction segments (in table order): the figures of the junction targets.

    Routes completed, AV contacts by kind, the largest wait, the smallest PET, the AV's time through each
    junction over the pooled median human's on the same movement (:func:`human_medians`), the humans'
    junction delay against the baseline's same-seed episode (:func:`delay_pairs`), the decision p50.
    """
    meds = human_medians(rows)
    delays = delay_pairs(rows, baseline)
    order: dict[str, list[dict]] = {}
    for r in rows:
        if r["status"] == "ok" and r.get("episode_junctions") is not None:
            order.setdefault(r["cell"], []).append(r)
    out = []
    for cell, rs in order.items():
        ratios = []
        for r in rs:
            for j in r.get("junctions") or []:
                med = meds.get((r["variant"], _jkey(j), j.get("movement")))
                if med and j.get("time_through_s"):
                    ratios.append(j["time_through_s"] / med)
        pets = [r["junction_min_pet_s"] for r in rs if r.get("junction_min_pet_s") is not None]
        waits = [r["junction_wait_max_s"] for r in rs if r.get("junction_wait_max_s") is not None]
        d = delays.get(cell)
        out.append({
            "cell": cell, "controller": rs[0]["controller"], "variant": rs[0]["variant"],
            "episodes": len({r["seed"] for r in rs}), "av_episodes": len(rs),
            "reached": sum(1 for r in rs if r["reached"]),
            "contacts": contact_sums(rs),
            "wait_max_s": max(waits, default=None),
            "min_pet_s": min(pets, default=None),
            "median_min_pet_s": _med(pets),
            "time_ratio_median": _med(ratios), "time_ratio_max": max(ratios, default=None),
            "time_ratio_within": sum(1 for x in ratios if x <= TIME_RATIO_TARGET), "passages": len(ratios),
            "baseline": rs[0]["controller"] == baseline,
            "delay_ratio_median": _med(d or []), "delay_ratio_max": max(d or [], default=None),
            "delay_pairs": len(d or []),
            "decision_p50_ms": _med([r["decision_p50_ms"] for r in rs]),
        })
    return out


def junction_markdown(js: list[dict]) -> str:
    """The junction table: one row per cell of :func:`junction_cells` (empty text when there are none)."""
    if not js:
        return ""
    lines = ["| cell | episodes | routes completed | AV contacts vehicle / AV / boundary | max wait [s] "
             "| min PET (median) [s] | time through / human median: median (max), ≤ 1.5× "
             f"| humans' junction time / {BASELINE}'s: median (max) [pairs] | decision p50 [ms] |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in js:
        k = c["contacts"]
        delay = ("baseline" if c["baseline"] else "—" if not c["delay_pairs"] else
                 f"{c['delay_ratio_median']:.2f} ({c['delay_ratio_max']:.2f}) [{c['delay_pairs']}]")
        lines.append(
            f"| {c['cell']} | {c['episodes']} | {c['reached']}/{c['av_episodes']} "
            f"({_pct(c['reached'], c['av_episodes'])}) | {k['vehicle']} / {k['av']} / {k['boundary']} "
            f"| {_f(c['wait_max_s'])} | {_f(c['min_pet_s'])} ({_f(c['median_min_pet_s'])}) "
            f"| {_f(c['time_ratio_median'], '{:.2f}')} ({_f(c['time_ratio_max'], '{:.2f}')}), "
            f"{c['time_ratio_within']}/{c['passages']} | {delay} | {_f(c['decision_p50_ms'])} |")
    return "\n".join(lines) + "\n"


def _seed_ranges(seeds: list[int]) -> str:
    """``1–12, 15`` for [1, ..., 12, 15]."""
    out, start = [], seeds[0]
    for a, b in zip(seeds, [*seeds[1:], None], strict=True):
        if b != a + 1:
            out.append(f"{start}" if start == a else f"{start}–{a}")
            start = b
    return ", ".join(out)


def _f(x: float | None, fmt: str = "{:.1f}") -> str:
    return "—" if x is None else fmt.format(x)


def _pct(k: int, n: int) -> str:
    return "—" if n == 0 else f"{100 * k / n:.0f} %"


def _contacts(road: dict) -> str:
    """``3 (2) vehicle 2, boundary 1``: the AVs' contacts, the episodes with one, the kinds that occurred."""
    kinds = ", ".join(f"{k} {n}" for k, n in road["contacts"].items() if n)
    return f"{sum(road['contacts'].values())} ({road['contact_episodes']})" + (f" {kinds}" if kinds else "")


def markdown(cs: list[dict]) -> str:
    """The report: one table of every cell, and one of the road metrics for cells on roads."""
    lines = ["| cell | episodes | failed | success per AV [95 % CI] | collision episodes | all AVs at goal "
             "| median time to goal [s] | decision p50 / p99 per AV [ms] | fallback steps |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for c in cs:
        n = c["episodes"]
        succ = ", ".join(f"{av} {_pct(a['reached'], a['n'])} [{100 * a['ci95'][0]:.0f}, {100 * a['ci95'][1]:.0f}]"
                         for av, a in c["per_av"].items())
        lat = ", ".join(f"{av} {_f(a['decision_p50_ms'])} / {_f(a['decision_p99_ms'])}"
                        for av, a in c["per_av"].items())
        lines.append(f"| {c['cell']} | {n} | {c['failed']} | {succ} | {c['collision_episodes']} "
                     f"({_pct(c['collision_episodes'], n)}) | {c['all_reached']} | {_f(c['time_to_goal_s'])} "
                     f"| {lat} | {c['fallback_steps']} |")
    road = [c for c in cs if c["road"]]
    if road:
        lines += ["", "| cell | AV contacts (episodes) | all segments | AV / human speed [m/s] | ratio "
                  "| human hard brakes per episode | min TTC [s] (median) | min lateral clearance [m] (median) |",
                  "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for c in road:
            r = c["road"]
            lines.append(f"| {c['cell']} | {_contacts(r)} | {100 * r['all_segments_share']:.0f} % "
                         f"| {_f(r['av_speed_mps'])} / {_f(r['human_speed_mps'])} | {_f(r['speed_ratio'], '{:.2f}')} "
                         f"| {_f(r['hard_brakes_per_episode'], '{:.2f}')} "
                         f"| {_f(r['min_ttc_s'], '{:.2f}')} ({_f(r['median_min_ttc_s'], '{:.2f}')}) "
                         f"| {_f(r['min_lateral_clearance_m'], '{:.2f}')} "
                         f"({_f(r['median_min_lateral_clearance_m'], '{:.2f}')}) |")
    return "\n".join(lines) + "\n"


def plots(cs: list[dict], folder: Path) -> list[Path]:
    """Success and collision episodes per cell (with 95 % intervals), latency and time-to-goal distributions."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [c["cell"] for c in cs]
    x = list(range(len(cs)))
    paths = []
    w = max(6.0, 0.6 * len(cs) + 2)

    def save(fig, name: str) -> None:
        fig.tight_layout()
        p = folder / name
        fig.savefig(p, dpi=100)
        plt.close(fig)
        paths.append(p)

    fig, axes = plt.subplots(1, 2, figsize=(2 * w, 4.5))
    for ax, key, title in ((axes[0], "success", "success per AV-episode"), (axes[1], "coll", "collision episodes")):
        vals, lo, hi = [], [], []
        for c in cs:
            if key == "success":
                k = sum(a["reached"] for a in c["per_av"].values())
                n = sum(a["n"] for a in c["per_av"].values())
            else:
                k, n = c["collision_episodes"], c["episodes"]
            p = k / n if n else 0.0
            a, b = wilson(k, n)
            vals.append(p)
            lo.append(p - a)
            hi.append(b - p)
        ax.bar(x, vals, yerr=[lo, hi], capsize=3, color="tab:green" if key == "success" else "tab:red")
        ax.set_xticks(x, names, rotation=60, ha="right", fontsize=7)
        ax.set_ylim(0, 1)
        ax.set_title(f"{title} (95 % Wilson interval)")
    save(fig, "success_collisions.png")

    for key, name, label in (("decision_p99s_ms", "latency.png", "decision p99 per AV-episode [ms]"),
                             ("times_to_goal_s", "time_to_goal.png", "time to goal [s]")):
        fig, ax = plt.subplots(figsize=(w, 4.5))
        data = [c[key] or [math.nan] for c in cs]
        ax.boxplot(data)
        ax.set_xticks([i + 1 for i in x], names, rotation=60, ha="right", fontsize=7)
        ax.set_ylabel(label)
        if key == "decision_p99s_ms" and any(v > 0 for d in data for v in d if v == v):
            ax.set_yscale("log")
        save(fig, name)
    return paths


FINISHED = ("ok", "failed")
"""The statuses of an episode that has ended (a row of one not yet run is ``missing``)."""


def complete_seeds(rows: list[dict]) -> tuple[list[dict], list[int]]:
    """The rows of the seeds whose episode has finished in every cell, and those seeds (ascending)."""
    cells_of = {r["cell"] for r in rows}
    done: dict[int, set[str]] = {}
    for r in rows:
        if r["status"] in FINISHED:
            done.setdefault(r["seed"], set()).add(r["cell"])
    seeds = sorted(k for k, c in done.items() if c == cells_of)
    keep = set(seeds)
    return [r for r in rows if r["seed"] in keep], seeds


def main(folder: Path, complete: bool = False) -> int:
    """``cosim report``: print the tables, write ``report.md`` and the plots into `folder`.

    `complete`: only the seeds every cell has finished (:func:`complete_seeds`), named above the tables.
    """
    if not (folder / results.TABLE).is_file():
        raise UserError(f"{folder}: not a study folder (no {results.TABLE}; made by cosim study)")
    rows = results.read_table(folder)
    head = ""
    if complete:
        rows, seeds = complete_seeds(rows)
        if not seeds:
            raise UserError(f"{folder}: --complete: no seed has finished in every cell yet")
        head = f"Seeds finished in every cell: {_seed_ranges(seeds)} ({len(seeds)}).\n\n"
    cs = cells(rows)
    text = head + markdown(cs)
    junctions = junction_markdown(junction_cells(rows))
    if junctions:
        text += "\n" + junctions
    (folder / "report.md").write_text(text)
    print(text, end="")
    for p in plots(cs, folder) if cs else []:
        print(f"wrote {p}")
    return 0
