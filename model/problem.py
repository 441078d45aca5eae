"""The paper's optimization problem: controls in, cost and 90 terminal constraints out.

cost = E / d + w * integral(sum_j T_lig_j^2) dt        (Anderson & Pandy 2001, Eqs. 1-2)
  E: metabolic energy of the half cycle (basal + activation + maintenance + shortening + work), J
  d: forward displacement of the whole-body centre of mass over the half cycle, m, passed
     through a smooth floor d_eff = (d + sqrt(d^2 + d0^2)) / 2 so a body that goes nowhere gets
     a large but finite, differentiable cost (d0 = ``distance_floor_m``)
  w = 0.001 (paper, Eq. 2)
constraints (90, zero = periodic): q(T) - M q(0) on 18 coordinates, qd(T) - M qd(0) on the
same 18, a(T) - a(0)[mirror] on the 54 muscles; M mirrors right/left (model.symmetry).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from .api import Evaluation, ProblemSpec, failed, perturb
from .configtools import ConfigError, doc, to_mapping
from .controls import ControlLayout, excitation_history, interpolation_table
from .gait2354 import COORDINATES, MODEL_VERSION, MUSCLE_MIRROR, N_MUSCLES
from .initial_state import InitialState, solve_initial_state
from .metabolics import MetabolicParams
from .symmetry import CONSTRAINED_COORDS, constraint_names, mirror_coordinates

TERMS = ("basal", "activation", "maintenance", "shortening", "work")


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
    metabolics: MetabolicParams = field(default_factory=MetabolicParams, metadata=doc(
        "table [gait.metabolics]: switches and constants of the metabolic model (default: OpenSim "
        "Bhargava2004MuscleMetabolicsProbe's defaults, model.metabolics)"))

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


@dataclass
class Nominal:
    """A simulated base point with snapshots at the control-node boundaries (worker cache)."""

    x: np.ndarray
    evaluation: Evaluation
    snapshots: dict  # step -> Simulator snapshot


class GaitProblem:
    """The walking problem. Holds one PyBullet simulator (one per process is enough)."""

    def __init__(self, config: GaitConfig = GaitConfig()):
        self.config = config
        self.layout = ControlLayout(nodes=config.nodes, duration_s=config.duration_s)
        self.n_steps = int(round(config.duration_s / config.dt_s))
        self._j, self._s = interpolation_table(self.layout, config.dt_s, self.n_steps)
        n = self.layout.n
        x0 = np.concatenate([np.full(self.layout.n_excitation, config.x0_excitation),
                             np.full(N_MUSCLES, config.x0_activation)])
        self.spec = ProblemSpec(
            name="gait", n=n, n_eq=2 * len(CONSTRAINED_COORDS) + N_MUSCLES, n_ineq=0,
            lower=np.zeros(n), upper=np.ones(n), x0=x0, digest=self._digest(),
            variable_names=tuple(self.layout.names()), eq_names=tuple(constraint_names()))
        self._nominal: Nominal | None = None

    def _digest(self) -> str:
        from importlib import resources
        data = b"".join(resources.files("model.data").joinpath(f).read_bytes()
                        for f in ("gait2354_bodies.json", "gait2392_muscles.json"))
        blob = json.dumps({"problem": "gait", "config": to_mapping(self.config), "model": MODEL_VERSION,
                           "data": hashlib.sha256(data).hexdigest()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()

    # -- lazily built heavy parts ---------------------------------------------------------
    @cached_property
    def sim(self):
        from .rollout import Simulator
        return Simulator(self.config.dt_s, metabolic_params=self.config.metabolics)

    @cached_property
    def initial(self) -> InitialState:
        return solve_initial_state(self.sim, self.config)

    def close(self) -> None:
        if "sim" in self.__dict__:
            self.sim.close()

    # -- evaluation -----------------------------------------------------------------------
    def _excitations(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        nodes, a0 = self.layout.split(x)
        return excitation_history(nodes, self._j, self._s), a0

    def _check_x(self, x) -> np.ndarray:
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.spec.n,):
            raise ValueError(f"gait: controls must have shape ({self.spec.n},), got {x.shape}")
        return x

    def _finish(self, end, a0: np.ndarray) -> Evaluation:
        init = self.initial
        if end.diverged:
            return failed(self.spec, end.reason, {"fell": 1.0})
        st = end.state
        d = float(end.com[0] - init.com[0])
        d0 = self.config.distance_floor_m
        d_eff = 0.5 * (d + np.sqrt(d * d + d0 * d0))
        total = float(st.energy.sum())
        cost = total / d_eff + self.config.ligament_weight * st.ligament_penalty
        c = np.array(CONSTRAINED_COORDS)
        eq = np.concatenate([
            end.q[c] - mirror_coordinates(init.q)[c],
            end.qd[c] - mirror_coordinates(init.qd)[c],
            st.a - a0[MUSCLE_MIRROR],
        ])
        if not (np.isfinite(cost) and np.all(np.isfinite(eq))):
            return failed(self.spec, "diverged: non-finite cost or constraints", {"fell": 1.0})
        fell = st.min_pelvis_height < self.config.fall_height_m
        info = {f"metabolic_{k}_J": float(v) for k, v in zip(TERMS, st.energy)}
        # the cost's work term is the net work (positive + negative), model.metabolics (E4)
        info.update(metabolic_work_positive_J=float(st.work_split[0]),
                    metabolic_work_negative_J=float(st.work_split[1]))
        info.update(metabolic_total_J=total, distance_m=d, speed_m_s=d / self.config.duration_s,
                    ligament_penalty=float(st.ligament_penalty), cost_per_m=total / d_eff,
                    fell=1.0 if fell else 0.0, min_pelvis_height_m=float(st.min_pelvis_height))
        return Evaluation(cost=float(cost), eq=eq, ineq=np.zeros(0), ok=True,
                          reason="fell" if fell else "", info=info)

    def _run(self, x: np.ndarray, snapshot_at=frozenset(), recorder=None):
        u_hist, a0 = self._excitations(x)
        init = self.initial
        state = self.sim.start(init.q, init.qd, a0)
        end, snaps = self.sim.run(state, u_hist, self.n_steps, snapshot_at, recorder)
        return end, snaps, a0

    def evaluate(self, x: np.ndarray) -> Evaluation:
        """Simulate the half cycle for controls x (810,) and return cost and constraints."""
        x = self._check_x(x)
        if not np.all(np.isfinite(x)):
            return failed(self.spec, "bad input: non-finite controls")
        end, _, a0 = self._run(x)
        return self._finish(end, a0)

    @cached_property
    def node_steps(self) -> tuple[int, ...]:
        """Steps at which each node's hat function begins (snapshot points)."""
        return tuple(int(np.searchsorted(self._j, k)) for k in range(self.layout.free_nodes))

    def nominal(self, x: np.ndarray) -> Nominal:
        """Simulate base x once, keeping PyBullet snapshots at the node boundaries."""
        x = self._check_x(x)
        if self._nominal is not None:
            if self._nominal.x.tobytes() == x.tobytes():  # the same bits, not just equal values
                return self._nominal
            for snap in self._nominal.snapshots.values():
                self.sim.forget(snap)
            self._nominal = None
        end, snaps, a0 = self._run(x, frozenset(self.node_steps[1:]))
        self._nominal = Nominal(x=x.copy(), evaluation=self._finish(end, a0), snapshots=snaps)
        return self._nominal

    def restart_step(self, index: int) -> int:
        """The step from which a perturbation of variable ``index`` must be re-simulated."""
        if self.layout.influence_start(index) == 0.0:
            return 0
        k = index % self.layout.free_nodes
        return self.node_steps[k - 1]

    def evaluate_perturbed(self, nominal: Nominal, index: int, step: float) -> Evaluation:
        """Evaluate perturb(nominal.x, index, step), re-simulating only from the step where
        variable ``index`` starts to act. Bitwise equal to ``evaluate`` of that point."""
        xp = perturb(nominal.x, index, step)
        n0 = self.restart_step(index)
        if n0 == 0 or n0 not in nominal.snapshots or not np.isfinite(xp[index]):
            return self.evaluate(xp)
        u_hist, a0 = self._excitations(xp)
        state = self.sim.restore(nominal.snapshots[n0])
        end, _ = self.sim.run(state, u_hist, self.n_steps)
        return self._finish(end, a0)

    def simulate(self, x: np.ndarray, metadata: dict | None = None):
        """Evaluate x and record the full trajectory: (Evaluation, Trajectory)."""
        from .rollout import Recorder
        x = self._check_x(x)
        rec = Recorder(self.sim)
        end, _, a0 = self._run(x, recorder=rec)
        ev = self._finish(end, a0)
        meta = {"half_cycle_s": repr(self.config.duration_s), "body_mass_kg": repr(self.sim.body.mass),
                "dt_s": repr(self.config.dt_s)}
        for k in ("metabolic_work_positive_J", "metabolic_work_negative_J"):
            if k in ev.info:  # the recorded rates hold only the net work: Table 1 reads these
                meta[k] = repr(ev.info[k])
        meta.update(metadata or {})
        return ev, rec.trajectory(meta)


__all__ = ["GaitConfig", "GaitProblem", "Nominal", "COORDINATES"]
