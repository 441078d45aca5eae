"""The gait problem's config ([gait] of a run config): the paper's problem by default, plus
the fields of the staged solves that build its starting point (model/problem.py uses them)."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .configtools import ConfigError, doc
from .contact import ContactParams
from .gait2354 import COORDINATES, MUSCLES
from .metabolics import MetabolicParams

#: Default tracked coordinates: the sagittal and frontal joint angles and the pelvis orientation
#: (transverse leg rotations, subtalar and mtp are left free: the reference's are least reliable
#: and the paper's model moves them little).
TRACKED_DEFAULT = ("pelvis_tilt", "pelvis_list", "pelvis_rotation",
                   "hip_flexion_r", "hip_adduction_r", "knee_angle_r", "ankle_angle_r",
                   "hip_flexion_l", "hip_adduction_l", "knee_angle_l", "ankle_angle_l",
                   "lumbar_extension", "lumbar_bending")
#: Fields added for the staged (tracking -> predictive) solves, with the values that give the
#: paper's problem; at these values they are left out of the digest (unchanged problem, same id).
STAGE_DEFAULTS = {"feasibility_weight": 0.0, "feasibility_deadzone": 0.0, "tracking_weight": 0.0, "tracking_scale": 1.0e4, "predictive_weight": 1.0,
                  "tracking_coordinates": TRACKED_DEFAULT, "tracking_samples": 14,
                  "velocity_constraint_scale": 1.0, "shooting_nodes": (), "terminal_band": 0.0,
                  "capped_activations": (), "activation_cap": 1.0}


@dataclass(frozen=True)
class GaitConfig:
    """Config of the gait problem (TOML section [gait])."""

    duration_s: float = field(default=0.56, metadata=doc("half-cycle length, s (default 0.56, paper)"))
    nodes: int = field(default=15, metadata=doc("excitation nodes per muscle incl. the tied last one (default 15, paper)"))
    dt_s: float = field(default=0.001, metadata=doc("simulation step, s (default 0.001)"))
    speed_m_s: float = field(default=1.25, metadata=doc(
        "initial forward pelvis speed, m/s (default 1.25 = treadmill 1.13 m/s x 0.62/0.56)"))
    velocity_scale: float = field(default=0.62 / 0.56, metadata=doc(
        "factor on the measured joint velocities at toe-off (default 0.62/0.56: the subject's half cycle was 0.62 s)"))
    ligament_weight: float = field(default=0.001, metadata=doc("weight w of the ligament penalty, 1/(N^2 m^2 s) (default 0.001, paper Eq. 2)"))
    distance_floor_m: float = field(default=0.05, metadata=doc("smoothing scale of the distance floor, m (default 0.05)"))
    fall_height_m: float = field(default=0.70, metadata=doc("pelvis height below which the body counts as fallen, m (default 0.70)"))
    x0_excitation: float = field(default=0.05, metadata=doc("default initial guess of every excitation node, 1 (default 0.05)"))
    x0_activation: float = field(default=0.05, metadata=doc("default initial guess of every initial activation, 1 (default 0.05)"))
    feasibility_weight: float = field(default=0.0, metadata=doc(
        "weight of the squared terminal constraints, each in units of its tolerance (0.5 deg, "
        "0.05 rad/s, 0.01), as least-squares residuals, the constraints themselves dropped: a "
        "feasibility-restoration stage, 1 (default 0 = off)"))
    feasibility_deadzone: float = field(default=0.0, metadata=doc(
        "feasibility stage: the residuals go through the smooth dead zone u - d tanh(u / d) "
        "(model.terminal.deadzone), d in tolerance units, so constraints well inside their "
        "tolerance stop pulling; 0 = plain residuals (default 0)"))
    tracking_weight: float = field(default=0.0, metadata=doc(
        "homotopy weight of the reference-tracking term, 1 (default 0 = the paper's problem)"))
    tracking_scale: float = field(default=1.0e4, metadata=doc(
        "J/m per rad^2 of mean-square tracking error (default 1e4: 10 deg RMS ~ 300 J/m, the size of the metabolic cost)"))
    predictive_weight: float = field(default=1.0, metadata=doc(
        "factor on the paper's cost E/d + w T_lig, 1 (default 1; 0 = pure tracking)"))
    tracking_coordinates: tuple[str, ...] = field(default=TRACKED_DEFAULT, metadata=doc(
        "coordinates tracked, gait2354 names (default: pelvis orientation, sagittal+frontal hip, knee, ankle, lumbar)"))
    tracking_samples: int = field(default=14, metadata=doc(
        "tracking sample times t_k = k T / M, k = 1..M, count M (default 14: every 40 ms)"))
    velocity_constraint_scale: float = field(default=1.0, metadata=doc(
        "divisor of the 18 rate constraints, rad/s (default 1 = the paper's formulation; ~3 scales them like angles)"))
    shooting_nodes: tuple[int, ...] = field(default=(), metadata=doc(
        "control nodes (1 .. nodes-2) at which a new shooting segment starts from a state that "
        "is itself a variable, with continuity defects as residuals (feasibility stage) or as "
        "equality constraints (model.multishoot); () = single shooting, the paper's method (default ())"))
    terminal_band: float = field(default=0.0, metadata=doc(
        "each terminal constraint as the band |c_i| <= terminal_band x its tolerance (0.5 deg, "
        "0.05 rad/s, 0.01; two inequalities) instead of c_i = 0, which finite differences cannot "
        "resolve below their noise; 0 = the paper's equalities (default 0)"))
    capped_activations: tuple[str, ...] = field(default=(), metadata=doc(
        "muscles (gait2354 names) whose initial activation a(0) is bounded above by "
        "activation_cap, a starting-point stage's bound: the periodicity constraint then bounds "
        "their mirrored partners' activation at T too (default (): none)"))
    activation_cap: float = field(default=1.0, metadata=doc(
        "upper bound of the capped_activations' a(0), 1 (default 1 = no bound)"))
    metabolics: MetabolicParams = field(default_factory=MetabolicParams, metadata=doc(
        "table [gait.metabolics]: switches and constants of the metabolic model (default: OpenSim "
        "Bhargava2004MuscleMetabolicsProbe's defaults, model.metabolics)"))
    contact: ContactParams = field(default_factory=ContactParams, metadata=doc(
        "table [gait.contact]: constants of the foot-ground contact, Eqs. (C1)-(C6) (default: "
        "model.contact's, the published results' model)"))

    def validate(self) -> None:
        if not 0.05 <= self.duration_s <= 5.0:
            raise ConfigError(f"duration_s must be in [0.05, 5] s, got {self.duration_s}")
        if not 3 <= self.nodes <= 200:
            raise ConfigError(f"nodes must be in [3, 200], got {self.nodes}")
        if not 1e-4 <= self.dt_s <= 5e-3:
            raise ConfigError(f"dt_s must be in [1e-4, 5e-3] s, got {self.dt_s}")
        steps = self.duration_s / self.dt_s
        if abs(steps - round(steps)) > 1e-6:
            raise ConfigError(f"duration_s / dt_s must be a whole number of steps, got {steps}")
        for name in ("x0_excitation", "x0_activation"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ConfigError(f"{name} must be in [0, 1], got {v}")
        if self.ligament_weight < 0 or self.distance_floor_m <= 0:
            raise ConfigError("ligament_weight must be >= 0 and distance_floor_m > 0")
        for name in ("tracking_weight", "predictive_weight"):
            v = getattr(self, name)
            if not (v >= 0 and np.isfinite(v)):
                raise ConfigError(f"{name} must be finite and >= 0, got {v}")
        if not (self.tracking_scale > 0 and np.isfinite(self.tracking_scale)):
            raise ConfigError(f"tracking_scale must be > 0, got {self.tracking_scale}")
        if not (self.feasibility_weight >= 0 and np.isfinite(self.feasibility_weight)):
            raise ConfigError(f"feasibility_weight must be finite and >= 0, got {self.feasibility_weight}")
        if not (0.0 <= self.feasibility_deadzone <= 10.0):
            raise ConfigError(f"feasibility_deadzone must be in [0, 10] tolerance units, got {self.feasibility_deadzone}")
        if self.feasibility_deadzone > 0 and self.feasibility_weight == 0:
            raise ConfigError("feasibility_deadzone needs feasibility_weight > 0 (it shapes that stage's residuals)")
        if self.feasibility_weight > 0 and self.tracking_weight > 0 and self.feasibility_deadzone > 0:
            raise ConfigError("feasibility_deadzone cannot be combined with tracking_weight > 0")
        if self.tracking_weight == 0 and self.predictive_weight == 0 and self.feasibility_weight == 0:
            raise ConfigError("tracking_weight, predictive_weight and feasibility_weight are all 0: nothing to minimise")
        if not 1 <= self.tracking_samples <= self.duration_s / self.dt_s:
            raise ConfigError(f"tracking_samples must be in [1, steps], got {self.tracking_samples}")
        bad = [c for c in self.tracking_coordinates if c not in COORDINATES]
        if bad or not self.tracking_coordinates or len(set(self.tracking_coordinates)) != len(self.tracking_coordinates):
            raise ConfigError(f"tracking_coordinates must be distinct gait2354 coordinates, got {bad or self.tracking_coordinates}")
        if not 0.0 <= self.terminal_band <= 1.0:
            raise ConfigError(f"terminal_band must be in [0, 1] (a fraction of the tolerances), got {self.terminal_band}")
        if self.terminal_band > 0 and (self.feasibility_weight > 0 or self.shooting_nodes):
            raise ConfigError("terminal_band is for the predictive single-shooting problem: not with "
                              "feasibility_weight > 0 or shooting_nodes")
        sn = tuple(self.shooting_nodes)
        if sn:
            if self.tracking_weight > 0:
                raise ConfigError("shooting_nodes cannot be combined with tracking_weight > 0 "
                                  "(multiple shooting is a feasibility or predictive stage)")
            if list(sn) != sorted(set(sn)) or not all(isinstance(k, int) and 1 <= k <= self.nodes - 2 for k in sn):
                raise ConfigError(f"shooting_nodes must be increasing distinct node indices in "
                                  f"[1, {self.nodes - 2}], got {list(sn)}")
        bad = [m for m in self.capped_activations if m not in MUSCLES]
        if bad or len(set(self.capped_activations)) != len(self.capped_activations):
            raise ConfigError(f"capped_activations must be distinct gait2354 muscle names, got {bad or list(self.capped_activations)}")
        if not 0.0 < self.activation_cap <= 1.0:
            raise ConfigError(f"activation_cap must be in (0, 1], got {self.activation_cap}")
        if not (self.velocity_constraint_scale > 0 and np.isfinite(self.velocity_constraint_scale)):
            raise ConfigError(f"velocity_constraint_scale must be > 0, got {self.velocity_constraint_scale}")
