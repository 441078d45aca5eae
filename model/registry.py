"""The problems a worker can evaluate, by name. A problem is built from its TOML section.

The coordinator needs only a problem's shape (``problem_spec``); a worker builds the problem
(``make_problem``). Building one is cheap by contract: what is heavy (the gait problem's
PyBullet body, its initial state) is made on the first evaluation, never by the constructor,
so the spec of a problem costs its config check and its digest.
"""
from __future__ import annotations

from typing import Any, Mapping

from .api import Problem, ProblemSpec
from .configtools import ConfigError, from_mapping

PROBLEMS: dict[str, str] = {
    "gait": "Anderson & Pandy (2001) half gait cycle: 810 controls, 90 terminal constraints (PyBullet)",
    "hs071": "Hock-Schittkowski 71: 4 variables, 1 equality, 1 inequality, f* = 17.0140173 (seconds)",
    "lsq_sphere": "least squares |x - t|^2 on the unit sphere: n variables, 1 equality, residuals; "
                  "x* = t/|t| (seconds)",
}


def problem_names() -> list[str]:
    return sorted(PROBLEMS)


def config_class(name: str) -> type:
    """The frozen config dataclass of problem ``name``'s TOML section (cheap: no problem is
    built); ConfigError for an unknown name."""
    if name == "hs071":
        from .hs071 import HS071Config
        return HS071Config
    if name == "lsq_sphere":
        from .lsq import LsqConfig
        return LsqConfig
    if name == "gait":
        from .problem import GaitConfig
        return GaitConfig
    raise ConfigError(f"unknown problem {name!r}; known: {', '.join(problem_names())}")


def make_problem(name: str, section: Mapping[str, Any] | None = None, where: str = "config") -> Problem:
    """Build problem ``name`` from its config table ``section`` (may be empty)."""
    if name not in PROBLEMS:
        raise ConfigError(f"{where}: unknown problem {name!r}; known: {', '.join(problem_names())}")
    config = from_mapping(config_class(name), dict(section or {}), f"{where} [{name}]")
    if name == "hs071":
        from .hs071 import HS071
        return HS071(config)
    if name == "lsq_sphere":
        from .lsq import LsqSphere
        return LsqSphere(config)
    if config.shooting_nodes:
        from .multishoot import MultipleShootingProblem
        return MultipleShootingProblem(config)
    from .problem import GaitProblem
    return GaitProblem(config)


def problem_spec(name: str, section: Mapping[str, Any] | None = None, where: str = "config") -> ProblemSpec:
    """The shape of problem ``name`` with config table ``section``: sizes, bounds, x0, digest
    (what the coordinator serves and checks results against); nothing is simulated."""
    return make_problem(name, section, where).spec
