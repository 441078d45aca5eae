"""Multiple shooting of the half cycle: a feasibility stage whose variables also hold the
body's state at a few control nodes, so the rollout is cut into segments.

Why (issue 8; ../shared/design/notes-converging-shooting.md 2.3): single shooting's
feasibility fit stalled at 2.5 x tolerance on whole-body roll and pitch, directions that the
810 controls reach only through the whole 0.56 s of nested steps; splitting the horizon
"reduces sensitivities and improves robustness" [PELL17] and is how 3D running was solved by
shooting [MOM]. It is an internal stage only: its controls then start the single-shooting
feasibility stage and the paper's problem (which stays single shooting, bit for bit).

Variables: the 810 controls (model.controls), then for each boundary b (a control node
``shooting_nodes[i]``, at step k_b) the state s_b = (q without pelvis_tx (22), qd (23) / 3,
lm / lopt (54), a (54), bristles / 1 cm (20)): STATE_SIZE = 173 values, scaled to O(1).
pelvis_tx is left out: the ground is flat, so the dynamics do not depend on it (a segment starts
at pelvis_tx = 0 and its forward displacement is added up).
Feasibility stage (feasibility_weight > 0), residuals: for each boundary the continuity
defect (state at the end of the segment before it minus s_b, in units of the tolerances
CONTINUITY_TOL: 0.5 deg / 5 mm, 0.05 rad/s (m/s), 1 % of lopt, 0.01 activation, 0.5 mm
bristle), then the 90 terminal residuals of the single-shooting feasibility stage
(model.problem). All residuals zero = a single-shooting rollout of the controls that is
periodic.
Predictive stage (feasibility_weight = 0): the paper's cost summed over the segments, and the
defects (in the scaled state's units) as equality constraints before the 90 terminal ones,
with tolerance EQ_TOL_FRACTION x CONTINUITY_TOL: a start for the paper's single-shooting
problem, which then only has to polish.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from .api import Evaluation, failed, perturb
from .configtools import ConfigError
from .gait2354 import COORD_INDEX, COORDINATES, MUSCLES, N_DOF, N_MUSCLES, muscle_table
from .problem import GaitConfig, GaitProblem

_TX = COORD_INDEX["pelvis_tx"]
_Q_KEEP = np.array([i for i in range(N_DOF) if i != _TX])
QD_SCALE = 3.0  # rad/s per unit: walking joint rates are a few rad/s (notes-converging-shooting 2.2)
BRISTLE_SCALE = 0.01  # m per unit: the slip length l_h of model.contact
N_BRISTLE = 20  # 10 contact points x (x, z)
STATE_SIZE = len(_Q_KEEP) + N_DOF + 2 * N_MUSCLES + N_BRISTLE  # 173

_TRANSLATIONS = {"pelvis_ty", "pelvis_tz"}


def _state_names() -> tuple[str, ...]:
    names = [f"q[{COORDINATES[i]}]" for i in _Q_KEEP] + [f"qd[{c}]" for c in COORDINATES]
    names += [f"lm[{m}]" for m in MUSCLES] + [f"a[{m}]" for m in MUSCLES]
    return tuple(names + [f"bristle[{p}][{ax}]" for p in range(N_BRISTLE // 2) for ax in "xz"])


STATE_NAMES = _state_names()


def _continuity_tol() -> np.ndarray:
    """(173,) tolerances of the continuity defects in the scaled state's units."""
    q = [0.005 if COORDINATES[i] in _TRANSLATIONS else np.deg2rad(0.5) for i in _Q_KEEP]
    return np.concatenate([q, np.full(N_DOF, 0.05 / QD_SCALE), np.full(N_MUSCLES, 0.01),
                           np.full(N_MUSCLES, 0.01), np.full(N_BRISTLE, 0.0005 / BRISTLE_SCALE)])


CONTINUITY_TOL = _continuity_tol()
#: Tolerance of a defect as an equality constraint, as a fraction of CONTINUITY_TOL: the
#: single-shooting rollout amplified defects ~5x at 01m (deploy/walking/01m_shooting.toml), so
#: 0.05 keeps the rollout's terminal constraints within ~1/4 of their tolerances.
EQ_TOL_FRACTION = 0.05
#: Bounds of a scaled state: angles within +-4 rad, rates within +-30 rad/s, fibres 0.2-2.0
#: lopt (the force-length curve is ~0 outside), activations [0, 1], bristles +-5 cm.
STATE_LOWER = np.concatenate([np.full(len(_Q_KEEP), -4.0), np.full(N_DOF, -10.0), np.full(N_MUSCLES, 0.2),
                              np.zeros(N_MUSCLES), np.full(N_BRISTLE, -5.0)])
STATE_UPPER = np.concatenate([np.full(len(_Q_KEEP), 4.0), np.full(N_DOF, 10.0), np.full(N_MUSCLES, 2.0),
                              np.ones(N_MUSCLES), np.full(N_BRISTLE, 5.0)])


def encode(q, qd, lm, a, bristle, lopt) -> np.ndarray:
    """(173,) scaled state from q (23,) rad/m, qd (23,), lm (54,) m, a (54,), bristle (10, 2) m."""
    return np.concatenate([np.asarray(q, np.float64)[_Q_KEEP], np.asarray(qd, np.float64) / QD_SCALE,
                           np.asarray(lm, np.float64) / lopt, np.asarray(a, np.float64),
                           np.asarray(bristle, np.float64).reshape(-1) / BRISTLE_SCALE])


def decode(s: np.ndarray, lopt) -> tuple[np.ndarray, ...]:
    """Inverse of encode with pelvis_tx = 0: (q (23,), qd (23,), lm (54,), a (54,), bristle (10, 2))."""
    s = np.asarray(s, dtype=np.float64)
    if s.shape != (STATE_SIZE,):
        raise ValueError(f"multishoot: a state has {STATE_SIZE} values, got shape {s.shape}")
    q = np.zeros(N_DOF)
    nq = len(_Q_KEEP)
    q[_Q_KEEP] = s[:nq]
    i = nq
    qd = s[i:i + N_DOF] * QD_SCALE
    i += N_DOF
    lm = s[i:i + N_MUSCLES] * lopt
    i += N_MUSCLES
    a = s[i:i + N_MUSCLES].copy()
    i += N_MUSCLES
    return q, qd, lm, a, (s[i:] * BRISTLE_SCALE).reshape(-1, 2)


@dataclass
class ShootingNominal:
    """A simulated base point (worker cache): per segment (RunEnd, com at its start (3,)),
    PyBullet snapshots at node steps inside segments, and the excitations (n_steps, 54)."""

    x: np.ndarray
    evaluation: Evaluation
    runs: list
    snapshots: dict
    u_hist: np.ndarray


class MultipleShootingProblem(GaitProblem):
    """GaitProblem over segments split at ``config.shooting_nodes``: the feasibility stage
    (defects as residuals) or the predictive one (defects as equalities), module doc."""

    def __init__(self, config: GaitConfig):
        if not config.shooting_nodes:
            raise ConfigError("MultipleShootingProblem needs [gait] shooting_nodes")
        super().__init__(config)
        base = self.spec
        self.n_controls = base.n
        F = self.layout.free_nodes
        self.boundaries = tuple(int(round(k * self.n_steps / F)) for k in config.shooting_nodes)
        edges = (0, *self.boundaries, self.n_steps)
        self.segments = tuple(zip(edges[:-1], edges[1:]))
        S = len(self.boundaries)
        s0 = encode(np.zeros(N_DOF), np.zeros(N_DOF), self.lopt, np.full(N_MUSCLES, config.x0_activation),
                    np.zeros((10, 2)), self.lopt)  # a placeholder: start this stage with --x0-from (lift)
        names = tuple(f"s{b}:{n}" for b in config.shooting_nodes for n in STATE_NAMES)
        defects = tuple(f"continuity@{b}:{n}" for b in config.shooting_nodes for n in STATE_NAMES)
        if self.feasibility:
            more = dict(n_res=S * STATE_SIZE + base.n_res, res_names=defects + base.res_names)
        else:
            more = dict(n_eq=S * STATE_SIZE + base.n_eq, eq_names=defects + base.eq_names,
                        eq_tol=np.concatenate([np.tile(EQ_TOL_FRACTION * CONTINUITY_TOL, S), base.eq_tol]))
        self.spec = dataclasses.replace(
            base, n=base.n + S * STATE_SIZE, lower=np.concatenate([base.lower, np.tile(STATE_LOWER, S)]),
            upper=np.concatenate([base.upper, np.tile(STATE_UPPER, S)]), x0=np.concatenate([base.x0, np.tile(s0, S)]),
            variable_names=base.variable_names + names, **more)

    @cached_property
    def lopt(self) -> np.ndarray:
        return muscle_table().lopt

    @cached_property
    def single(self) -> GaitProblem:
        """The single-shooting problem of the same config (for simulate: a real rollout)."""
        return GaitProblem(dataclasses.replace(self.config, shooting_nodes=()))

    def close(self) -> None:
        super().close()
        if "single" in self.__dict__:
            self.single.close()

    def _state(self, x: np.ndarray, i: int) -> np.ndarray:
        """The scaled state variable starting segment i >= 1."""
        o = self.n_controls + (i - 1) * STATE_SIZE
        return x[o:o + STATE_SIZE]

    def _start(self, i: int, x: np.ndarray, a0: np.ndarray):
        """(SimState, com (3,)) at the start of segment i."""
        if i == 0:
            init = self.initial
            return self.sim.start(init.q, init.qd, a0), init.com
        state = self.sim.start_at(self.segments[i][0], *decode(self._state(x, i), self.lopt))
        return state, self.sim.body.com()[0]

    def _simulate(self, x, nominal: ShootingNominal | None = None, first: dict | None = None,
                  keep_snapshots: bool = False):
        """Run the segments; with a nominal, only those in ``first`` (segment -> first step that
        differs from the nominal), each from the latest nominal snapshot at or before it."""
        u_hist, a0 = self._excitations(x[:self.n_controls])
        runs, snaps = [], {}
        for i, (k0, k1) in enumerate(self.segments):
            if nominal is not None and i not in first:
                runs.append(nominal.runs[i])  # unchanged inputs: the same bits
                continue
            f = first[i] if nominal is not None else k0
            at = [s for s in (nominal.snapshots if nominal is not None else ()) if k0 < s <= f]
            if at:
                state, com0 = self.sim.restore(nominal.snapshots[max(at)]), nominal.runs[i][1]
            else:
                state, com0 = self._start(i, x, a0)
            want = frozenset(s for s in self.node_steps[1:] if k0 < s < k1) if keep_snapshots else frozenset()
            end, got = self.sim.run(state, u_hist, k1, want)
            snaps.update(got)
            runs.append((end, com0))
        return self._combine(x, runs, a0), runs, snaps, u_hist

    def _combine(self, x: np.ndarray, runs, a0: np.ndarray) -> Evaluation:
        from .rollout import RunEnd, SimState
        for end, _ in runs:
            if end.diverged:
                return failed(self.spec, end.reason, {"fell": 1.0})
        last = runs[-1][0]
        ends = [e.state for e, _ in runs]
        d = sum(float(e.com[0] - c0[0]) for e, c0 in runs)
        com = np.array(self.initial.com, dtype=np.float64)
        com[0] += d
        whole = SimState(self.n_steps, last.state.lm, last.state.a, last.state.bristle,
                         np.sum([s.energy for s in ends], axis=0), float(sum(s.ligament_penalty for s in ends)),
                         float(min(s.min_pelvis_height for s in ends)), np.sum([s.work_split for s in ends], axis=0))
        ev = self._finish(RunEnd(whole, last.q, last.qd, com, False, ""), a0)
        if not ev.ok:
            return ev
        defect = np.concatenate([
            encode(e.q, e.qd, e.state.lm, e.state.a, e.state.bristle, self.lopt) - self._state(x, i + 1)
            for i, (e, _) in enumerate(runs[:-1])])
        if not np.all(np.isfinite(defect)):
            return failed(self.spec, "diverged: non-finite segment end state", {"fell": 1.0})
        cont = defect / np.tile(CONTINUITY_TOL, len(runs) - 1)
        if not self.feasibility:
            info = dict(ev.info, max_continuity_ratio=float(np.max(np.abs(cont))))
            return dataclasses.replace(ev, eq=np.concatenate([defect, ev.eq]), info=info)
        w = self.spec.res_weight * float(cont @ cont)
        info = dict(ev.info, continuity_cost=w, max_continuity_ratio=float(np.max(np.abs(cont))))
        info["feasibility_cost"] = info.get("feasibility_cost", 0.0) + w
        return dataclasses.replace(ev, cost=ev.cost + w, res=np.concatenate([cont, ev.res]), info=info)

    # -- the Problem protocol ------------------------------------------------------------
    def evaluate(self, x: np.ndarray) -> Evaluation:
        """Simulate every segment of x (n,) and return the residuals (continuity, terminal)."""
        x = self._check_x(x)
        if not np.all(np.isfinite(x)):
            return failed(self.spec, "bad input: non-finite variables")
        return self._simulate(x)[0]

    def nominal(self, x: np.ndarray) -> ShootingNominal:
        x = self._check_x(x)
        if self._nominal is not None:
            if self._nominal.x.tobytes() == x.tobytes():
                return self._nominal
            for snap in self._nominal.snapshots.values():
                self.sim.forget(snap)
            self._nominal = None
        ev, runs, snaps, u_hist = self._simulate(x, keep_snapshots=True)
        self._nominal = ShootingNominal(x.copy(), ev, runs, snaps, u_hist)
        return self._nominal

    def _first_changed(self, nominal: ShootingNominal, xp: np.ndarray, index: int) -> dict:
        """Segment -> first step whose inputs differ between nominal.x and xp (one variable)."""
        if index >= self.n_controls:
            i = 1 + (index - self.n_controls) // STATE_SIZE
            return {i: self.segments[i][0]}
        if index >= self.layout.n_excitation:  # an initial activation: segment 0's start
            return {0: 0}
        u_p, _ = self._excitations(xp[:self.n_controls])
        rows = np.flatnonzero(np.any(u_p != nominal.u_hist, axis=1))
        out = {}
        for i, (k0, k1) in enumerate(self.segments):
            r = rows[(rows >= k0) & (rows < k1)]
            if r.size:
                out[i] = int(r[0])
        return out

    def evaluate_perturbed(self, nominal: ShootingNominal, index: int, step: float) -> Evaluation:
        """evaluate(perturb(nominal.x, index, step)), re-simulating only the segments the
        variable reaches, each from the latest snapshot before its first change: bitwise equal."""
        xp = perturb(nominal.x, index, step)
        if not np.isfinite(xp[index]):
            return self.evaluate(xp)
        return self._simulate(xp, nominal, self._first_changed(nominal, xp, index))[0]

    def constraints_of(self, ev: Evaluation) -> np.ndarray:
        """(90,) the terminal constraints (the residuals or equalities after the defects)."""
        k = len(self._res_unit)
        if self.feasibility:
            res = np.asarray(ev.res, dtype=np.float64)
            return super().constraints_of(dataclasses.replace(ev, res=res[len(res) - k:]))
        return np.asarray(ev.eq, dtype=np.float64)[-k:]

    def lift(self, x: np.ndarray, from_nodes: tuple[int, ...] = ()) -> np.ndarray:
        """Variables (n,) from another stage's x: its controls (810,), followed by its own
        boundary states at control nodes ``from_nodes`` (a multiple-shooting stage split
        elsewhere; () = single shooting). Each of this stage's boundary states is simulated
        from the latest state x knows before it (the initial state, or one of its boundaries),
        so a single-shooting start has every defect at 0 and a multiple-shooting one keeps the
        trajectory it had. x of this stage's own shape is returned as it is."""
        x = np.asarray(x, dtype=np.float64)
        from_nodes = tuple(int(k) for k in from_nodes)
        if x.shape == (self.spec.n,) and from_nodes in ((), tuple(self.config.shooting_nodes)):
            return x
        nc = self.n_controls
        if x.shape != (nc + len(from_nodes) * STATE_SIZE,):
            raise ConfigError(f"multiple shooting: a start needs {nc} controls (+ {STATE_SIZE} per "
                              f"boundary of its own stage, here {list(from_nodes)}) or {self.spec.n} "
                              f"variables, got {x.size} values")
        F = self.layout.free_nodes
        known = {int(round(k * self.n_steps / F)): x[nc + j * STATE_SIZE:nc + (j + 1) * STATE_SIZE]
                 for j, k in enumerate(from_nodes)}
        u_hist, a0 = self._excitations(x[:nc])
        init = self.initial
        state, at = self.sim.start(init.q, init.qd, a0), 0
        parts = [x[:nc]]
        for k in self.boundaries:
            if k in known:
                parts.append(known[k].copy())
                continue
            starts = [b for b in known if at < b < k]
            if starts:  # a later known boundary state: start from it
                at = max(starts)
                state = self.sim.start_at(at, *decode(known[at], self.lopt))
            end, _ = self.sim.run(state, u_hist, k)
            if end.diverged:
                raise ConfigError(f"multiple shooting: the start's rollout diverged before step {k}: {end.reason}")
            s = encode(end.q, end.qd, end.state.lm, end.state.a, end.state.bristle, self.lopt)
            if np.any(s < STATE_LOWER) or np.any(s > STATE_UPPER):
                bad = [STATE_NAMES[j] for j in np.flatnonzero((s < STATE_LOWER) | (s > STATE_UPPER))[:5]]
                raise ConfigError(f"multiple shooting: the start's state at step {k} is outside the state bounds ({', '.join(bad)})")
            parts.append(s)
            state, at = end.state, k
        return np.concatenate(parts)

    def simulate(self, x: np.ndarray, metadata: dict | None = None):
        """The single-shooting rollout of x's controls, recorded: (Evaluation, Trajectory) of
        model.problem.GaitProblem (what the controls really do, defects included)."""
        x = self._check_x(x)
        return self.single.simulate(x[:self.n_controls], metadata)


__all__ = ["MultipleShootingProblem", "STATE_SIZE", "STATE_NAMES", "encode", "decode", "CONTINUITY_TOL"]
