"""The preference's weights: :class:`PreferenceConfig` (paper eq. 29–31)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class PreferenceConfig:
    """Weights of the reward R (eq. 30) and the inverse temperature β (eq. 29)."""

    beta: float = 1.0
    """Inverse temperature β of C_β ∝ exp(β R) [-]."""
    goal: float = 1.0
    """λ_goal: weight of the distance to the goal position [1/m]."""
    heading: float = 6.0
    """λ_heading: weight of the heading error (|sin Δh| for spots, (1 - cos Δh)/2 for exits) [-]."""
    speed: float = 1.0
    """λ_speed: weight of the speed near a spot (park at rest) [s/m]."""
    heading_radius: float = 5.0
    """r_heading: the heading term fades in as exp(-d / r_heading) near the goal [m]."""
    speed_radius: float = 1.5
    """r_speed: the speed term fades in as exp(-d / r_speed) near a spot [m]."""
    lateral: float = 3.0
    """k: a spot's distance is ``sqrt(u² + (k w)²)`` in the spot frame (u along the axis, w across), a
    funnel that makes the AV line up with the spot before it drives in [-]."""
    safety: float = 6.0
    """λ_safety: weight of the clearance hinge φ, per obstacle [-]."""
    margin: float = 0.6
    """Clearance below which the safety hinge starts [m]."""
    boundary_margin: float = 0.35
    """Clearance to the boundary below which its hinge starts [m] (spots touch the wall)."""
    collide: float = 60.0
    """λ_collide: penalty of a state that overlaps a vehicle or leaves the area [-]."""
    infeasible: float = 1000.0
    """Spots only: penalty of a state whose footprint, as predicted (no uncertainty shrink), overlaps a
    parked car or leaves the lot [-]. Those obstacles are where they are; the soft ``collide`` also counts
    conflicts that only the uncertainty margins predict, and when every candidate has some of those
    (near a wall, with another AV coming) it alone does not rank driving through a parked car below
    waiting (docs/controllers.md)."""
    smooth: float = 0.2
    """λ_smooth: weight of the squared action change, actions scaled by their half-range [-]."""
    kappa: float = 1.0
    """κ: clearances shrink by κ predicted position std (chance-constraint style) [-]."""
    other_growth: float = 0.3
    """Clearances to vehicles that may move (humans, other AVs) shrink by this times the look-ahead time
    [m/s]: constant-velocity extrapolation is the mean, not a promise; without it two AVs that each
    predict the other to hold its speed plan to pass in the same gap."""
    max_others: int = 8
    """Only the nearest this many other vehicles count (bounded cost per decision)."""
    progress: float = 0.2
    """Exits only: λ_progress, reward per metre of progress ``u`` along the exit's heading (it keeps
    growing past the exit: the next segment's exit is further on) [1/m]. Small against ``collide``: the
    progress lost by braking from cruise speed over the horizon must not outweigh a predicted collision."""
    cruise_speed: float = 13.89
    """Exits only: cap of the cruise speed ``v_c = min(vehicle.max_speed, cruise_speed)`` [m/s] (the
    built-in roads' 50 km/h limit)."""
    overspeed: float = 4.0
    """Exits only: λ_over, weight of ``max(0, |v| - v_c)²`` [s²/m²] (in a lot: ``lot_overspeed``)."""
    lot_overspeed: float = 20.0
    """Spots only: λ_lot, weight of ``max(0, |v| - lot_speed)²`` [s²/m²]; larger than the road's
    ``overspeed``, which the distance gained by driving faster outweighs in a lot."""
    infeasible_gap: float = 0.1
    """Spots only: a predicted gap to a parked car or the boundary below this counts as infeasible [m]
    (the 0.2 s planning step moves the car up to 0.7 m between checks; a corner can dip in between)."""
    lot_speed: float = 3.0
    """Spots only: the lot's speed limit, forward or reverse [m/s] (≈ 10 km/h): contacts in a lot happen
    mostly above it (docs/controllers.md)."""
    exit_lateral: float = 0.3
    """Exits only: weight of the lateral distance to the free goal on the exit edge, faded in as
    ``exp(-|u| / exit_lateral_radius)`` [1/m]."""
    exit_lateral_radius: float = 20.0
    """Exits only: fade radius of the lateral term [m]."""
    exit_other_growth: float = 0.1
    """Exits only: ``other_growth`` on a road [m/s]. Traffic there moves along the road: the lot's margin
    makes the AV brake hard whenever a human overtakes it with a normal gap."""

    pass_gap_time: float = 0.0175
    """Exits only: the gap kept to another vehicle grows by this times the relative speed [s] (clearances
    and the expected collision cost count from it): ``sin(1°) · 1 s``, the lateral drift of a 1° heading
    error over a 1 s reaction, at the speed the two close or pass at."""

    def __post_init__(self) -> None:
        for name in (
            "beta",
            "heading_radius",
            "speed_radius",
            "lateral",
            "margin",
            "boundary_margin",
            "cruise_speed",
            "lot_speed",
            "exit_lateral_radius",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"PreferenceConfig.{name} must be > 0, got {getattr(self, name)!r}")
        for name in (
            "goal",
            "heading",
            "speed",
            "safety",
            "collide",
            "infeasible",
            "infeasible_gap",
            "lot_overspeed",
            "smooth",
            "kappa",
            "other_growth",
            "progress",
            "overspeed",
            "exit_lateral",
            "exit_other_growth",
            "pass_gap_time",
        ):
            if not getattr(self, name) >= 0:
                raise ValueError(f"PreferenceConfig.{name} must be >= 0, got {getattr(self, name)!r}")
