"""The paper's control vector: excitation nodes per muscle plus the initial activations.

Reading of Anderson & Pandy (2001), "Computational Solution", used here (the text allows more
than one): each excitation history has ``nodes`` = 15 nodes equally spaced over the half
cycle, t_k = k T / (nodes - 1), k = 0..14, with linear interpolation between nodes. The LAST
node of every muscle is not free: it equals the FIRST node of the muscle's left/right mirror
(the paper's continuity rule, so the mirrored second half cycle starts where this one ends).
Free variables: 54 x 14 excitation nodes + 54 initial activations = 810, the paper's count.
The paper also quotes a node spacing of 37.3 ms (= 0.56 s / 15); with 15 nodes spanning the
whole 0.56 s the spacing is 40 ms. We keep the count (810) and the end-to-end span, and say so.

Layout of x (all in [0, 1]):
    x[m * F + k]  for muscle m (MUSCLES order), free node k = 0..F-1, F = nodes - 1;
    x[54 * F + m] initial activation of muscle m.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .gait2354 import MUSCLE_MIRROR, MUSCLES, N_MUSCLES


@dataclass(frozen=True)
class ControlLayout:
    """Index arithmetic for x. ``nodes`` counts the tied terminal node too (paper: 15)."""

    nodes: int
    duration_s: float

    @property
    def free_nodes(self) -> int:
        return self.nodes - 1

    @property
    def n_excitation(self) -> int:
        return N_MUSCLES * self.free_nodes

    @property
    def n(self) -> int:
        return self.n_excitation + N_MUSCLES

    def node_times(self) -> np.ndarray:
        """(nodes,) s, times of all nodes including the tied terminal one."""
        return np.linspace(0.0, self.duration_s, self.nodes)

    def excitation_index(self, muscle: int, node: int) -> int:
        if not (0 <= muscle < N_MUSCLES and 0 <= node < self.free_nodes):
            raise IndexError(f"no free excitation node (muscle {muscle}, node {node})")
        return muscle * self.free_nodes + node

    def activation_index(self, muscle: int) -> int:
        return self.n_excitation + muscle

    def split(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """x (n,) -> (node values (nodes, 54) with the tied terminal row filled in, a0 (54,))."""
        x = np.asarray(x, dtype=np.float64)
        if x.shape != (self.n,):
            raise ValueError(f"controls must have shape ({self.n},), got {x.shape}")
        free = x[: self.n_excitation].reshape(N_MUSCLES, self.free_nodes).T  # (F, 54)
        terminal = free[0, MUSCLE_MIRROR]  # last node of m = first node of mirror(m)
        return np.vstack([free, terminal[None, :]]), x[self.n_excitation:].copy()

    def join(self, free_nodes: np.ndarray, a0: np.ndarray) -> np.ndarray:
        """Inverse of split for the free part: (F, 54) nodes and (54,) a0 -> x (n,)."""
        free_nodes = np.asarray(free_nodes, dtype=np.float64)
        if free_nodes.shape != (self.free_nodes, N_MUSCLES):
            raise ValueError(f"free nodes must have shape ({self.free_nodes}, {N_MUSCLES})")
        return np.concatenate([free_nodes.T.reshape(-1), np.asarray(a0, dtype=np.float64)])

    def influence_start(self, index: int) -> float:
        """Earliest time (s) at which variable ``index`` can change the simulation.

        Node k's hat function starts at t_{k-1}; node 0 is also the mirror muscle's terminal
        node (influence from t_{nodes-2}), so node 0 and the initial activations act from 0.
        """
        if not 0 <= index < self.n:
            raise IndexError(f"control index {index} out of range 0..{self.n - 1}")
        if index >= self.n_excitation:
            return 0.0
        k = index % self.free_nodes
        return 0.0 if k == 0 else float(self.node_times()[k - 1])

    def names(self) -> list[str]:
        """Human-readable name of every variable, in x order."""
        out = [f"u[{MUSCLES[m]}][{k}]" for m in range(N_MUSCLES) for k in range(self.free_nodes)]
        return out + [f"a0[{name}]" for name in MUSCLES]

    def mirror(self, x: np.ndarray) -> np.ndarray:
        """The controls of the mirrored body: right and left muscles swapped."""
        nodes, a0 = self.split(x)
        return self.join(nodes[:-1, MUSCLE_MIRROR], a0[MUSCLE_MIRROR])


def interpolation_table(layout: ControlLayout, dt: float, n_steps: int) -> tuple[np.ndarray, np.ndarray]:
    """For each step n (time n dt): the node segment j (n_steps,) and fraction s (n_steps,) so
    that u(t_n) = N[j] + (N[j+1] - N[j]) s. Elementwise (no BLAS), so a node's value changes u
    only inside its own hat function, bit for bit."""
    t = np.arange(n_steps) * dt
    h = layout.duration_s / layout.free_nodes
    j = np.minimum((t / h).astype(np.int64), layout.free_nodes - 1)
    # Exact node times t_j = j*h computed the same way as node_times() up to rounding; s is
    # clipped by construction to [0, 1) except at the end.
    s = (t - j * h) / h
    return j, s


def excitation_history(nodes: np.ndarray, j: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(n_steps, 54) excitations from node values (nodes, 54) by linear interpolation."""
    lo = nodes[j]
    return lo + (nodes[j + 1] - lo) * s[:, None]
