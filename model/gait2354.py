"""The model data (OpenSim gait2354 skeleton, gait2392 muscles; CC BY 3.0, see
model/data/LICENSE-NOTES.md), loaded once.

Order conventions used everywhere in gaitopt:
- coordinates: gait2354's ``dof_list`` order (23 names, ``COORDINATES``; gait2392 has the same
  skeleton);
- muscles: the paper's 54 actuators (``model.actuators.ACTUATORS``, e.g. ``PFEV_r``), each
  lumping gait2392 muscles (``MUSCLES``).
Frames are Y-up, X forward, Z right; knee flexion is negative.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np

from .actuators import ACTUATORS

MODEL_VERSION = "gait2354-skeleton+gait2392-ap2001-actuators@20a888b9+gaitopt-2"
#: m/s^2, gravity of the gait2354 model file, along -Y (data/GAIT2354_SUMMARY.md); the one value
#: the body, the contact model, the initial state and the recordings' body weight all use
GRAVITY = 9.80665


def _load(name: str) -> dict:
    return json.loads(resources.files("model.data").joinpath(name).read_text())


@lru_cache(maxsize=None)
def bodies_json() -> dict:
    """The raw converted body/joint data (see data/GAIT2354_SUMMARY.md)."""
    return _load("gait2354_bodies.json")


@lru_cache(maxsize=None)
def initial_state_json() -> dict:
    """Measured coordinates at left toe-off (for the initial state; caveats inside)."""
    return _load("initial_state_left_toe_off.json")


@lru_cache(maxsize=None)
def reference_half_cycle_json() -> dict:
    """Measured coordinates over one half cycle (initial guesses and comparison plots only)."""
    return _load("reference_half_cycle.json")


COORDINATES: tuple[str, ...] = tuple(d["name"] for d in bodies_json()["dof_list"])
N_DOF = len(COORDINATES)  # 23
COORD_INDEX = {n: i for i, n in enumerate(COORDINATES)}
#: True for the 20 rotational coordinates (pelvis_tx/ty/tz are translations).
ROTATIONAL = np.array([d["motion_type"] == "rotational" for d in bodies_json()["dof_list"]])

MUSCLES: tuple[str, ...] = ACTUATORS
N_MUSCLES = len(MUSCLES)  # 54
MUSCLE_INDEX = {n: i for i, n in enumerate(MUSCLES)}
TOTAL_MASS = float(sum(b["mass"] for b in bodies_json()["bodies"]))  # 75.1646 kg


def mirror_name(name: str) -> str:
    """The left/right partner of a coordinate or muscle name (unchanged if unsided)."""
    if name.endswith("_r"):
        return name[:-2] + "_l"
    if name.endswith("_l"):
        return name[:-2] + "_r"
    return name


#: MUSCLE_MIRROR[i] = index of the left/right mirror of muscle i (all 54 are paired).
MUSCLE_MIRROR = np.array([MUSCLE_INDEX[mirror_name(n)] for n in MUSCLES])


@dataclass(frozen=True)
class MuscleTable:
    """Per-muscle parameters, each shape (54,), SI units, in MUSCLES order."""

    fmax: np.ndarray  # N, peak isometric force
    lopt: np.ndarray  # m, optimal fibre length
    lts: np.ndarray  # m, tendon slack length
    alpha0: np.ndarray  # rad, pennation at optimal fibre length
    vmax: np.ndarray  # m/s, max shortening velocity = 10 lopt/s (paper; Zajac 1989)


@lru_cache(maxsize=None)
def muscle_table() -> MuscleTable:
    """The 54 actuators' parameters by the lumping rule of model.actuators: Fmax summed over
    the members, lopt / tendon slack / pennation their Fmax-weighted means."""
    from . import actuators, geometry  # geometry needs this module's names: import late
    ms = actuators.members()
    fmax = np.bincount([m.actuator for m in ms], weights=[m.fmax for m in ms], minlength=N_MUSCLES)
    lopt_m, lts_m = actuators.member_fibre_tendon(geometry.member_lengths(np.zeros(N_DOF)))
    lopt = actuators.lumped(lopt_m)
    return MuscleTable(
        fmax=fmax,
        lopt=lopt,
        lts=actuators.lumped(lts_m),
        alpha0=actuators.lumped([m.alpha0 for m in ms]),
        vmax=10.0 * lopt,
    )


def body(name: str) -> dict:
    """The raw record of one body (mass, mass_center, inertia, joint) by name."""
    for b in bodies_json()["bodies"]:
        if b["name"] == name:
            return b
    raise KeyError(f"gait2354 has no body {name!r}")
