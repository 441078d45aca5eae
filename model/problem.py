"""The paper's optimization problem: controls in, cost and 90 terminal constraints out.

cost = E / d + w * integral(sum_j T_lig_j^2) dt        (Anderson & Pandy 2001, Eqs. 1-2)
  E: metabolic energy of the half cycle (basal + activation + maintenance + shortening + work), J
  d: forward displacement of the whole-body centre of mass over the half cycle, m, passed
     through a smooth floor d_eff = (d + sqrt(d^2 + d0^2)) / 2 so a body that goes nowhere gets
     a large but finite, differentiable cost (d0 = ``distance_floor_m``)
  w = 0.001 (paper, Eq. 2)
constraints (90, zero = periodic): q(T) - M q(0) on 18 coordinates, qd(T) - M qd(0) on the
same 18, a(T) - a(0)[mirror] on the 54 muscles; M mirrors right/left (model.symmetry).

Optional, for building a starting point (all off by default, so the paper's problem is
unchanged bit for bit, digest included):
* tracking: cost = predictive_weight * (E/d + w T_lig) + tracking_weight * tracking_scale *
  mean_{k,j} (q_j(t_k) - q_ref_j(t_k))^2 over the tracked coordinates j at M sample times
  t_k = k T / M (k = 1..M), q_ref = data/reference_half_cycle.json time-normalised (its 0.62 s
  onto the problem's T by phase). The residuals q - q_ref (rad) are returned in
  ``Evaluation.res`` with ``ProblemSpec.res_weight`` = tracking_weight * tracking_scale / (M J),
  so the optimizer can build a Gauss-Newton Hessian from its own finite differences.
* feasibility_weight > 0: the 90 terminal constraints become residuals in units of their
  tolerances (cost + feasibility_weight |r|^2, the constraints dropped). With tracking as well
  (a stage that restores periodicity while it pulls chosen angles towards the reference), the
  residuals are the 90 followed by the tracking ones scaled by sqrt(w_track / feasibility_weight),
  w_track the tracking res_weight above, and res_weight = feasibility_weight.
* velocity_constraint_scale: the 18 rate constraints are divided by it (1 = the paper's
  formulation; ~3 rad/s puts them on the scale of the angle constraints, see
  ``GaitProblem.terminal_eq`` for the residuals in the paper's units).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .api import Evaluation, ProblemSpec, failed, perturb
from .configtools import ConfigError, to_mapping
from .contact import ContactParams
from .controls import ControlLayout, excitation_history, interpolation_table
from .gait2354 import COORDINATES, MODEL_VERSION, MUSCLE_MIRROR, MUSCLES, N_MUSCLES
from .gaitconfig import STAGE_DEFAULTS, TRACKED_DEFAULT, GaitConfig  # noqa: F401 (re-exported)
from .initial_state import InitialState, solve_initial_state
from .symmetry import CONSTRAINED_COORDS, constraint_names, mirror_coordinates
from .terminal import deadzone, deadzone_inverse, problem_tolerances

TERMS = ("basal", "activation", "maintenance", "shortening", "work")


@dataclass
class Nominal:
    """A simulated base point with snapshots at the control-node boundaries (worker cache)."""

    x: np.ndarray
    evaluation: Evaluation
    snapshots: dict  # step -> Simulator snapshot
    samples: np.ndarray | None = None  # tracked coordinates at the tracking steps (tracking only)


class GaitProblem:
    """The walking problem. Holds one PyBullet simulator (one per process is enough)."""

    def __init__(self, config: GaitConfig = GaitConfig(), engine: str | None = None):
        """engine: how the simulator drives PyBullet (model.rollout.Simulator: "capi", the
        default, or "python"; bitwise the same results, so it is not part of the problem)."""
        self.config = config
        self.engine = engine
        self.layout = ControlLayout(nodes=config.nodes, duration_s=config.duration_s)
        self.n_steps = int(round(config.duration_s / config.dt_s))
        self._j, self._s = interpolation_table(self.layout, config.dt_s, self.n_steps)
        n = self.layout.n
        x0 = np.concatenate([np.full(self.layout.n_excitation, config.x0_excitation),
                             np.full(N_MUSCLES, config.x0_activation)])
        self.tracking = tracking_reference(config, self.n_steps) if config.tracking_weight > 0 else None
        n_res, w_res, res_names = 0, 0.0, ()
        if self.tracking is not None:
            steps, ref = self.tracking
            n_res = ref.size
            w_res = config.tracking_weight * config.tracking_scale / n_res
            res_names = tuple(f"{c}@{k * config.dt_s:.3f}s" for k in steps
                              for c in config.tracking_coordinates)
        self._track_idx = np.array([COORDINATES.index(c) for c in config.tracking_coordinates])
        names, n_eq = tuple(constraint_names()), 2 * len(CONSTRAINED_COORDS) + N_MUSCLES
        eq_tol = problem_tolerances(constraint_names(), config.velocity_constraint_scale)
        self.feasibility = config.feasibility_weight > 0
        # the 90 constraints become the residuals (Gauss-Newton on them), each divided by its
        # tolerance: |r_i| <= 1 is "met", so one number ([optimizer] res_target) ends the stage
        self._res_unit = eq_tol
        self.band = config.terminal_band * eq_tol  # (90,) problem units; 0 = equalities
        ineq_names: tuple[str, ...] = ()
        # both residual kinds (a feasibility stage that also tracks): ONE weight, the
        # feasibility weight; the tracking block is scaled by sqrt(w_track / w_feas) so that
        # res_weight |r|^2 is the sum of the two terms
        self._track_scale = 1.0
        if self.feasibility:
            if self.tracking is not None:
                self._track_scale = float(np.sqrt(w_res / config.feasibility_weight))
                n_res, res_names = n_eq + n_res, names + res_names
            else:
                n_res, res_names = n_eq, names
            w_res = config.feasibility_weight
            names, n_eq, eq_tol = (), 0, np.zeros(0)
        elif config.terminal_band > 0:
            # g = (band - c, band + c) >= 0: inside the band is feasible, and the QP's
            # linearised constraints bind only at its edges
            ineq_names = tuple(f"{nm} <= band" for nm in names) + tuple(f"{nm} >= -band" for nm in names)
            names, n_eq, eq_tol = (), 0, np.zeros(0)
        self.spec = ProblemSpec(
            name="gait", n=n, n_eq=n_eq, n_ineq=len(ineq_names), ineq_names=ineq_names,
            lower=np.zeros(n), upper=self._upper(), x0=np.minimum(x0, self._upper()), digest=self._digest(),
            variable_names=tuple(self.layout.names()), eq_names=names,
            n_res=n_res, res_weight=w_res, res_names=res_names,
            # issue 8's tolerances (0.5 deg, 0.05 rad/s, 0.01) in this problem's units: the
            # optimizer's feasibility for convergence is "periodic enough to be a result"
            eq_tol=eq_tol)
        self._nominal: Nominal | None = None

    def _upper(self) -> np.ndarray:
        """(n,) upper bounds of the controls: 1, or activation_cap for the capped a(0)."""
        upper = np.ones(self.layout.n)
        for name in self.config.capped_activations:
            upper[self.layout.activation_index(MUSCLES.index(name))] = self.config.activation_cap
        return upper

    def _digest(self) -> str:
        from importlib import resources
        data = b"".join(resources.files("model.data").joinpath(f).read_bytes()
                        for f in ("gait2354_bodies.json", "gait2392_muscles.json"))
        cfg = to_mapping(self.config)
        for k, v in STAGE_DEFAULTS.items():  # the paper's problem keeps the digest it always had
            if getattr(self.config, k) == v:
                cfg.pop(k, None)
        if self.config.contact == ContactParams():  # the contact table came later: same rule
            cfg.pop("contact", None)
        if self.config.feasibility_weight > 0:  # residuals in tolerance units since d9a0361+1
            cfg["feasibility_residuals"] = "per-tolerance"
        blob = json.dumps({"problem": "gait", "config": cfg, "model": MODEL_VERSION,
                           "data": hashlib.sha256(data).hexdigest()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()

    # -- lazily built heavy parts ---------------------------------------------------------
    @cached_property
    def sim(self):
        from .rollout import Simulator
        return Simulator(self.config.dt_s, metabolic_params=self.config.metabolics,
                         contact_params=self.config.contact, engine=self.engine)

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

    def _finish(self, end, a0: np.ndarray, samples: np.ndarray | None = None) -> Evaluation:
        """Cost and constraints from the end of a run; samples (M, J): the tracked coordinates
        at the tracking steps but the last (None without tracking)."""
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
        dqd = end.qd[c] - mirror_coordinates(init.qd)[c]
        if self.config.velocity_constraint_scale != 1.0:
            dqd = dqd / self.config.velocity_constraint_scale
        eq = np.concatenate([
            end.q[c] - mirror_coordinates(init.q)[c],
            dqd,
            st.a - a0[MUSCLE_MIRROR],
        ])
        res, ineq = np.zeros(0), np.zeros(0)
        extra = {}
        if self.config.terminal_band > 0:
            ineq, eq = np.concatenate([self.band - eq, self.band + eq]), np.zeros(0)
        if self.tracking is not None:
            _, ref = self.tracking
            q_s = np.vstack([samples, end.q[self._track_idx][None, :]])
            tres = (q_s - ref).reshape(-1)
            res = self._track_scale * tres
            track = self.spec.res_weight * float(res @ res)
            extra = {"paper_cost": float(cost), "tracking_cost": track,
                     "tracking_rms_deg": float(np.degrees(np.sqrt(np.mean(tres * tres))))}
            cost = self.config.predictive_weight * cost + track
        if self.feasibility:
            ratio, eq = eq / self._res_unit, np.zeros(0)
            dz = self.config.feasibility_deadzone
            fres = deadzone(ratio, dz) if dz > 0 else ratio
            feas = self.spec.res_weight * float(fres @ fres)
            extra.update({"paper_cost": extra.get("paper_cost", float(cost)), "feasibility_cost": feas,
                          "max_violation_ratio": float(np.max(np.abs(ratio)))})
            cost = (cost if self.tracking is not None else self.config.predictive_weight * cost) + feas
            res = fres if self.tracking is None else np.concatenate([fres, res])
        elif self.tracking is None and self.config.predictive_weight != 1.0:
            cost = self.config.predictive_weight * cost
        if not (np.isfinite(cost) and np.all(np.isfinite(eq)) and np.all(np.isfinite(res)) and np.all(np.isfinite(ineq))):
            return failed(self.spec, "diverged: non-finite cost, constraints or residuals", {"fell": 1.0})
        fell = st.min_pelvis_height < self.config.fall_height_m
        info = {f"metabolic_{k}_J": float(v) for k, v in zip(TERMS, st.energy)}
        # the cost's work term is the net work (positive + negative), model.metabolics (E4)
        info.update(metabolic_work_positive_J=float(st.work_split[0]),
                    metabolic_work_negative_J=float(st.work_split[1]))
        info.update(metabolic_total_J=total, distance_m=d, speed_m_s=d / self.config.duration_s,
                    ligament_penalty=float(st.ligament_penalty), cost_per_m=total / d_eff,
                    fell=1.0 if fell else 0.0, min_pelvis_height_m=float(st.min_pelvis_height))
        info.update(extra)
        return Evaluation(cost=float(cost), eq=eq, ineq=ineq, ok=True,
                          reason="fell" if fell else "", info=info, res=res)

    def constraints_of(self, ev: Evaluation) -> np.ndarray:
        """(90,) the terminal constraints of an evaluation in this problem's scaling: its
        equalities, or its residuals in a feasibility stage (where they replace them)."""
        if self.feasibility:
            res = np.asarray(ev.res, dtype=np.float64)[:self._res_unit.size]  # tracking ones follow
            dz = self.config.feasibility_deadzone
            return (deadzone_inverse(res, dz) if dz > 0 else res) * self._res_unit
        if self.config.terminal_band > 0:
            g = np.asarray(ev.ineq, dtype=np.float64)
            k = g.size // 2
            return 0.5 * (g[k:] - g[:k])
        return np.asarray(ev.eq, dtype=np.float64)

    def terminal_eq(self, eq: np.ndarray) -> np.ndarray:
        """The constraint residuals in the paper's units (rad, rad/s, 1): undoes
        velocity_constraint_scale."""
        eq = np.array(eq, dtype=np.float64, copy=True)
        k = len(CONSTRAINED_COORDS)
        eq[k:2 * k] *= self.config.velocity_constraint_scale
        return eq

    def _sampler(self, start_step: int = 0):
        """A recorder (duck-typed like rollout.Recorder) keeping the tracked coordinates at the
        tracking steps >= start_step, or None without tracking."""
        if self.tracking is None:
            return None
        return _Sampler(self.tracking[0][:-1], self._track_idx, self.config.dt_s, start_step)

    def _run(self, x: np.ndarray, snapshot_at=frozenset(), recorder=None):
        u_hist, a0 = self._excitations(x)
        init = self.initial
        state = self.sim.start(init.q, init.qd, a0)
        end, snaps = self.sim.run(state, u_hist, self.n_steps, snapshot_at, recorder)
        return end, snaps, a0

    def _run_sampled(self, x: np.ndarray, snapshot_at=frozenset()):
        sampler = self._sampler()
        end, snaps, a0 = self._run(x, snapshot_at, sampler)
        return end, snaps, a0, (None if sampler is None else sampler.rows())

    def evaluate(self, x: np.ndarray) -> Evaluation:
        """Simulate the half cycle for controls x (810,) and return cost and constraints."""
        x = self._check_x(x)
        if not np.all(np.isfinite(x)):
            return failed(self.spec, "bad input: non-finite controls")
        end, _, a0, samples = self._run_sampled(x)
        return self._finish(end, a0, samples)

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
        end, snaps, a0, samples = self._run_sampled(x, frozenset(self.node_steps[1:]))
        self._nominal = Nominal(x=x.copy(), evaluation=self._finish(end, a0, samples), snapshots=snaps,
                                samples=samples)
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
        if n0 == 0 or n0 not in nominal.snapshots or not np.isfinite(xp[index]) \
                or (self.tracking is not None and nominal.samples is None):
            return self.evaluate(xp)
        u_hist, a0 = self._excitations(xp)
        state = self.sim.restore(nominal.snapshots[n0])
        sampler = self._sampler(n0)
        end, _ = self.sim.run(state, u_hist, self.n_steps, recorder=sampler)
        samples = None
        if sampler is not None:
            # before n0 the perturbed run is the nominal one, bit for bit: take its samples
            samples = sampler.rows(before=nominal.samples)
        return self._finish(end, a0, samples)

    def lift(self, x: np.ndarray, from_nodes: tuple[int, ...] = ()) -> np.ndarray:
        """A start x (n,) from another stage's variables: x itself, or the controls at the
        head of a multiple-shooting stage's (n + 173 per boundary in from_nodes, model.multishoot)."""
        from .multishoot import STATE_SIZE
        x = np.asarray(x, dtype=np.float64)
        n = self.spec.n
        if x.ndim == 1 and x.size > n and (x.size - n) % STATE_SIZE == 0:
            return x[:n].copy()
        return x

    def simulate(self, x: np.ndarray, metadata: dict | None = None):
        """Evaluate x and record the full trajectory: (Evaluation, Trajectory)."""
        from .rollout import Recorder
        x = self._check_x(x)
        rec = Recorder(self.sim)
        sampler = self._sampler()
        end, _, a0 = self._run(x, recorder=_Both(rec, sampler) if sampler is not None else rec)
        samples = None if sampler is None else sampler.rows()
        ev = self._finish(end, a0, samples)
        meta = {"half_cycle_s": repr(self.config.duration_s), "body_mass_kg": repr(self.sim.body.mass),
                "dt_s": repr(self.config.dt_s)}
        for k in ("metabolic_work_positive_J", "metabolic_work_negative_J"):
            if k in ev.info:  # the recorded rates hold only the net work: Table 1 reads these
                meta[k] = repr(ev.info[k])
        meta.update(metadata or {})
        return ev, rec.trajectory(meta)


# ------------------------------------------------------------------------------ tracking
def tracking_reference(config: GaitConfig, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """(steps (M,), reference (M, J) rad): the tracking sample steps round(k n_steps / M),
    k = 1..M (the last is the end of the half cycle), and the reference half cycle's tracked
    coordinates there, interpolated linearly in phase = step / n_steps (time-normalised: the
    file's 0.62 s half cycle is mapped onto the problem's duration)."""
    from .gait2354 import reference_half_cycle_json
    M = config.tracking_samples
    steps = np.array([int(round(k * n_steps / M)) for k in range(1, M + 1)], dtype=np.int64)
    if len(set(steps.tolist())) != M or steps[0] < 1:
        raise ConfigError(f"tracking_samples {M}: sample steps collide for {n_steps} steps")
    ref = reference_half_cycle_json()
    phase = np.asarray(ref["phase"], dtype=np.float64)
    s = steps / float(n_steps)
    cols = [np.deg2rad(np.interp(s, phase, np.asarray(ref["coordinates"][c], dtype=np.float64)))
            for c in config.tracking_coordinates]
    return steps, np.column_stack(cols)


class _Sampler:
    """Keeps q[idx] at the given steps (the start-of-step state, i.e. after that many steps);
    called like rollout.Recorder.add by Simulator.run."""

    def __init__(self, steps, idx: np.ndarray, dt: float, start_step: int = 0):
        self.steps = {int(s): k for k, s in enumerate(steps)}
        self.idx, self.dt, self.start = idx, dt, start_step
        self.data: dict[int, np.ndarray] = {}

    def add(self, t, q, *rest) -> None:
        n = int(round(t / self.dt))
        k = self.steps.get(n)
        if k is not None and n >= self.start:
            self.data[k] = np.array(q[self.idx], dtype=np.float64)

    def rows(self, before: np.ndarray | None = None) -> np.ndarray | None:
        """(M-1, J) samples; rows of steps < start come from ``before``. None if incomplete
        (a run that stopped early, e.g. diverged: _finish then fails anyway)."""
        out = np.empty((len(self.steps), len(self.idx)))
        for n, k in self.steps.items():
            if n < self.start:
                if before is None:
                    return None
                out[k] = before[k]
            elif k in self.data:
                out[k] = self.data[k]
            else:
                return np.full_like(out, np.nan)
        return out


class _Both:
    """Feeds one Simulator.run to two recorders."""

    def __init__(self, a, b):
        self.a, self.b = a, b

    def add(self, *args) -> None:
        self.a.add(*args)
        self.b.add(*args)


__all__ = ["GaitConfig", "GaitProblem", "Nominal", "COORDINATES", "tracking_reference"]
