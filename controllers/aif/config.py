"""The AIF controller's settings: :class:`AIFConfig`."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, NamedTuple

from controllers.aif.efe import EFEConfig
from controllers.aif.vfe import VFEConfig
from controllers.preference import PreferenceConfig


@dataclass(frozen=True)
class AIFConfig:
    """AIF controller settings (docs/controllers.md gives the reasons for the defaults)."""

    horizon_s: float = 4.0
    """Planning horizon [s]: T = round(horizon_s / (plan_step · dt)) planning steps (:meth:`steps`)."""
    plan_step_s: float = 0.2
    """Planning step [s]: round(plan_step_s / dt) control periods, at least 1; rollouts advance that long per
    step and hold each action that long, so the horizon looks further for the same cost."""
    n_prior: int = 48
    """Candidates sampled from the predictor's action distribution."""
    n_local: int = 40
    """Candidates around the previous plan."""
    requery_s: float = 0.8
    """Query the predictor every this long along each candidate [s] (round(requery_s / planning step) planning
    steps, at least 1; its action is held in between)."""
    local_std: tuple[float, float] = (2.0, 0.35)
    """Std of the perturbations of the previous plan (throttle [m/s²], steer [rad])."""
    local_corr: float = 0.8
    """AR(1) correlation of successive perturbations [-]."""
    prior_scale: float = 1.0
    """Scale of the predictor's std when sampling candidates (1: the predictor's own) [-]."""
    primitive_speeds: tuple[float, ...] = (0.4, 1.2)
    """Target speeds of the manoeuvre candidates [m/s] (slow ones to creep the last metre)."""
    two_phase: bool = True
    """Add the two-phase manoeuvres (one direction, then the other) to the candidates."""
    straighten_locks: tuple[float, ...] = (1.0,)
    """Spots only: the turn-and-straighten manoeuvres' steering, as fractions of full lock, either way [-]:
    the lock held, then straight on in the same direction (:func:`~controllers.aif.candidates._primitives`),
    the way every turn into a space ends. Empty: none."""
    straighten_at: tuple[float, ...] = (0.125, 0.25, 0.5, 0.75)
    """Spots only: when the turn-and-straighten manoeuvres straighten, as fractions of ``horizon_s`` [-]
    (at 4 s: after 1, 2 and 3 s), rounded to a planning step: the turn's end anywhere in the horizon."""
    selection: Literal["argmin", "sample", "average"] = "argmin"
    """argmin G, a sample of q(π), or the q(π)-weighted mean sequence."""
    cruise_fractions: tuple[float, ...] = (1.0, 0.75, 0.5, 0.25)
    """Exits only: target speeds of the cruise candidates as fractions of the cruise speed ``v_c``
    (``PreferenceConfig.cruise_speed``, capped by the vehicle's maximum) [-]."""
    cruise_offsets: tuple[float, ...] = (0.0, 1.2, -1.2, 2.5, -2.5)
    """Exits only: lateral targets of the cruise candidates [m], relative to the AV's current offset
    from the segment's centre line (0: keep it; positive: drift left), plus the centre line itself;
    clipped to the room the segment's width leaves (its half width less half the AV's and
    ``pref.boundary_margin``). Each is tracked closed-loop inside the rollout (pure pursuit)."""
    share_plan: bool = True
    """Send the chosen rollout's poses with each command (``Command.plan``, at most ``MAX_PLAN`` of them): the
    other AVs' controllers then predict this AV along its intended path as well as at constant velocity
    (docs/controllers.md)."""
    hold_when_parked: bool = True
    """Once in the spot (:data:`~controllers.preference.HOLD_TOL`) brake and stay: Algorithm 1 line 13 runs
    *until* parked."""
    reentry: bool = True
    """Spots only: an AV that has got nowhere near its spot without being in it (askew, or off to one side)
    for ``reentry_after`` seconds, or anywhere else for ``reentry_far_after`` seconds, pulls out to a staging
    pose on the spot's axis, ``reentry_distance`` out in the aisle, and then enters again
    (docs/controllers.md): the pull-out-and-re-enter is longer than the planning horizon, so the planner
    alone does not find it."""
    reentry_after: float = 3.0
    """Seconds within ``reentry_still`` of one place, within ``reentry_radius`` of the spot, before re-entering [s]."""
    reentry_still: float = 0.3
    """Moving less than this far from where it was counts as getting nowhere for the re-entry trigger [m]:
    an AV at rest, or one fidgeting back and forth at ±0.25 m/s, but not one creeping in."""
    reentry_radius: float | None = None
    """Distance of the AV's centre from the spot's centre within which getting nowhere triggers a re-entry [m];
    ``None``: the spot's width (beside the spot or in its mouth, not yet past a neighbour)."""
    reentry_distance: float | None = None
    """Staging pose: this far from the spot's centre toward the aisle, on its axis [m]; ``None``: half the spot's
    depth + half the AV's length + ``reentry_clearance`` (the AV wholly out of the space), at most the aisle's
    middle when the aisle is too narrow for that clearance on both sides."""
    reentry_clearance: float = 1.0
    """Gap between the staging AV's near end and the spot's mouth [m]: room for the neighbours' corners as the
    AV turns in."""
    reentry_reached: tuple[float, float] = (0.6, 10.0)
    """The staging pose counts as reached within this position [m] and axis heading [deg] error (any speed) and,
    on the spot's axis, lined up with the spot (:meth:`~controllers.aif.behaviour.SpotBehaviour.lined_up`)."""
    reentry_timeout: float = 10.0
    """Give up the staging pose after this long and head for the spot again [s]."""
    reentry_far_after: float = 8.0
    """Farther than ``reentry_radius`` from the spot: seconds of getting nowhere before heading for the staging
    pose all the same [s]. An AV wedged in a wrong space or askew in the aisle sits in a local minimum of the
    spot's funnel (every way out first moves it away from the spot's axis); longer than ``reentry_after``
    because far from the spot getting nowhere is mostly waiting for another car to pass."""
    approach_row: float | None = None
    """Spots only: an AV whose centre is less than this far in front of its spot's centre along the spot's axis
    (in the spot's row of spaces) and farther than ``approach_lateral`` to the side of the axis, or in the
    opposite row (``approach_aisle``), heads for the staging pose first: out of the row, down the aisle [m]
    (0: off; ``None``: half the spot's depth). Driving along a row through free spaces toward the spot ends
    against the first parked car in the way (docs/controllers.md)."""
    approach_lateral: float | None = None
    """Farther than this from the spot's axis [m] counts as off to the side for ``approach_row``; ``None``: one
    and a half spot widths (the AV would have to cross at least one other space to reach its own)."""
    approach_aisle: float | None = None
    """Farther than ``approach_row + approach_aisle`` in front of the spot's centre the AV is in the opposite row
    of spaces and heads for the staging pose first as well [m]; ``None``: the aisle's width."""
    turn_in: bool = True
    """Spots off an aisle too narrow to turn onto the spot's axis but from its far side (``Distances.turn_in``
    short of a turning radius beyond the staging pose's distance from the mouth): an AV in the aisle more
    than 45° off the way it ends (``either``: either way along the axis), at the first decision or when it
    heads for a staging pose from a row or from far, heads for a turn-in pose first
    (:meth:`~controllers.aif.behaviour.SpotBehaviour.turn_in`): the turn into a space takes a turning radius
    of run-up along the aisle, which an AV already in front of the spot lacks. ``forward`` turns in forward,
    ``reverse`` backs in from a pose past the spot's axis, ``either`` takes the nearer of the two it reaches
    (:meth:`~controllers.aif.behaviour.SpotBehaviour.backs_in`); only where the turn ends out of the mouth."""
    turn_in_slack: float = 0.5
    """A turn-in pose counts as reached where the full-lock turn from where the AV stops
    (:meth:`~controllers.aif.behaviour.SpotBehaviour.turn_end`) ends lined up with the spot within this share
    of its slack (spot width less the AV's) [-]: an error along the aisle at the start ends as an offset
    across the axis one for one; the rest of the slack is for the turn's own error."""
    reentry_lateral: float = 1.0
    """``PreferenceConfig.lateral`` while heading for a staging pose [-]: a plain distance. The spot's funnel
    (``lateral`` = 3) lines a car up with the space's sides; a staging pose is out in the aisle, and with the
    funnel backing out of a space at an angle first moves the car off the staging pose's axis and scores
    worse than standing still."""
    unstick: bool = True
    """Spots only: an AV that has not moved more than ``unstick_still`` for ``unstick_after`` seconds,
    plus ``unstick_stagger`` for every AV in view with a smaller id, plans for ``unstick_time`` seconds
    without the growing margin to vehicles that may move (``PreferenceConfig.other_growth``): two AVs
    that each pad the other by it can stand facing each other for good (docs/controllers.md)."""
    unstick_still: float = 0.5
    """Moving less than this far from where it was counts as not getting anywhere [m]."""
    unstick_after: float = 5.0
    """Seconds without getting anywhere before the first AV in id order drops the growing margin [s]."""
    unstick_stagger: float = 2.0
    """Extra seconds per AV in view with a smaller id, so that one AV moves first [s]."""
    unstick_time: float = 3.0
    """How long the growing margin stays off once dropped [s]."""
    invert_gains: bool = True
    """Command the action a candidate intends divided by the VFE monitor's action gains (within the command
    bounds): the predictor's proposals, the stop, the manoeuvres' speed tracking and the braking then act on
    the plant as they would on the nominal model, instead of only being rolled out weaker (docs/mismatch.md).
    A steering gain below 1 widens the turning circle, which no command within the bounds undoes: the
    manoeuvres then also run at their target speeds times the ratio of the minimum turning radii (at most
    ``max_speed``, :func:`~controllers.aif.candidates.manoeuvre_speeds`), so that a held full-lock
    manoeuvre turns as far in the horizon as on the nominal vehicle. The identity while the gains are 1."""
    pref: PreferenceConfig = field(default_factory=PreferenceConfig)
    """Preference C_β (eq. 29–31)."""
    efe: EFEConfig = field(default_factory=lambda: EFEConfig(gamma=0.5, terminal=10.0))
    """EFE weights and the policy precision γ."""
    vfe: VFEConfig = field(default_factory=VFEConfig)
    """Prediction-error monitor and online refinement."""

    def __post_init__(self) -> None:
        if not (self.horizon_s > 0 and self.plan_step_s > 0 and self.requery_s > 0) or self.n_prior < 1 \
                or self.n_local < 0:
            raise ValueError(f"AIFConfig: horizon_s, plan_step_s, requery_s > 0, n_prior >= 1 and n_local >= 0 "
                             f"required: {self}")

    def steps(self, dt: float) -> Steps:
        """The horizon, planning step and re-query interval in counts at control period ``dt`` [s].

        Each is the nearest integer, at least 1 (at 0.1 s: 20 planning steps of 2 periods, re-query every 4).
        """
        k = max(1, round(self.plan_step_s / dt))
        return Steps(max(1, round(self.horizon_s / (k * dt))), k, max(1, round(self.requery_s / (k * dt))))


class Steps(NamedTuple):
    """:meth:`AIFConfig.steps`: the seconds of the config in counts at one control period."""

    horizon: int
    """Planning steps T."""
    plan_step: int
    """Control periods per planning step."""
    requery: int
    """Planning steps between predictor queries."""
