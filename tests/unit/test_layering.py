"""The import rules between gaitopt's packages (docs/ARCHITECTURE.md), checked on the source.

Every ``import`` and ``from ... import`` of every module is read with ``ast`` (function-local
and TYPE_CHECKING imports included: they are dependencies all the same), relative imports are
resolved against the module's package, and each import of one of our packages must be allowed
for the importing module's layer:

    protocol      protocol only                      (the wire and the shared file formats)
    model         model core only                    (the physics; never model.io)
    model.io      model, protocol.mcap, protocol.files   (outputs beside the physics)
    coordinator   coordinator, protocol, model.api / model.registry / model.configtools
    worker        worker, protocol, model core
    deploy        anything; and nothing imports deploy

plus the third-party confinements: zenoh only in protocol/transport.py, pybullet only in
model/body.py, the mcap library only in protocol/mcap.py.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGES = ("protocol", "model", "coordinator", "worker", "deploy")

#: layer -> module prefixes it may import ("model" means the core: model.io is its own layer)
ALLOWED = {
    "protocol": ("protocol",),
    "model": ("model",),
    "model.io": ("model", "model.io", "protocol.mcap", "protocol.files"),
    "coordinator": ("coordinator", "protocol", "model.api", "model.registry", "model.configtools"),
    "worker": ("worker", "protocol", "model"),
    "deploy": PACKAGES,  # (and model.io)
}
#: third-party module -> the one module of ours that may import it
CONFINED = {"zenoh": "protocol.transport", "pybullet": "model.body", "mcap": "protocol.mcap"}


def layer_of(module: str) -> str | None:
    """The layer of one of our modules ("model.io" for model.io.*, else its package)."""
    if module == "model.io" or module.startswith("model.io."):
        return "model.io"
    top = module.split(".", 1)[0]
    return top if top in PACKAGES else None


def _within(module: str, prefix: str) -> bool:
    return module == prefix or module.startswith(prefix + ".")


def allowed(importer: str, target: str) -> bool:
    """May module ``importer`` import module ``target`` (both ours)?"""
    src, dst = layer_of(importer), layer_of(target)
    if src == "deploy" or dst == "deploy":
        return src == "deploy"
    if dst == "model.io":  # "model" in ALLOWED means the core, never the outputs
        return src == "model.io"
    return any(_within(target, p) for p in ALLOWED[src])


def module_name(path: Path, root: Path) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool, known: set[str]) -> list[tuple[int, str]]:
    """(line, imported module) of every import in ``source`` (module ``module``), relative
    ones resolved; ``from X import Y`` also yields X.Y when that is one of the ``known`` modules."""
    package = module if is_package else module.rpartition(".")[0]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".") if package else []
                base = base[:len(base) - (node.level - 1)] if node.level > 1 else base
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            subs = [f"{mod}.{a.name}" for a in node.names if f"{mod}.{a.name}" in known]
            # "from pkg import module" imports that module; "from pkg import name", pkg itself
            out += [(node.lineno, t) for t in subs] if len(subs) == len(node.names) else \
                [(node.lineno, mod)] + [(node.lineno, t) for t in subs]
    return out


def violations(sources: dict[str, tuple[str, bool]]) -> list[str]:
    """The broken rules in ``sources`` (module name -> (source text, is a package __init__))."""
    known = set(sources)
    bad = []
    for module, (text, is_pkg) in sorted(sources.items()):
        for line, target in imports_of(text, module, is_pkg, known):
            top = target.split(".", 1)[0]
            if top in CONFINED and not _within(module, CONFINED[top]):
                bad.append(f"{module}:{line} imports {target} (only {CONFINED[top]} may)")
            if layer_of(target) is not None and not allowed(module, target):
                bad.append(f"{module}:{line} imports {target} ({layer_of(module)} may not "
                           f"import {layer_of(target)})")
    return bad


def repository_sources(root: Path = REPO) -> dict[str, tuple[str, bool]]:
    out = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg).rglob("*.py")):
            out[module_name(path, root)] = (path.read_text(), path.name == "__init__.py")
    return out


def test_the_repository_keeps_the_import_rules():
    sources = repository_sources()
    assert {"protocol.transport", "model.body", "model.io.record", "coordinator.sqp",
            "worker.service", "deploy.cli"} <= set(sources)
    assert violations(sources) == []


# ------------------------------------------------------------------- the checker itself
def _one(module: str, text: str, is_pkg: bool = False) -> list[str]:
    """The violations of one synthetic module among the repository's (empty) modules."""
    sources = {name: ("", pkg) for name, (_, pkg) in repository_sources().items()}
    sources[module] = (text, is_pkg)
    return violations(sources)


@pytest.mark.parametrize("module, text", [
    ("model.problem", "import coordinator.service\n"),
    ("model.problem", "def f():\n    from coordinator import sqp\n"),  # function-local
    ("model.rollout", "from model.io.record import write_trajectory_mcap\n"),
    ("model.rollout", "from .io import record\n"),  # relative, into the outputs
    ("protocol.site", "from model.configtools import ConfigError\n"),
    ("protocol.site", "from ..model import api\n"),
    ("coordinator.service", "from model.problem import GaitProblem\n"),
    ("coordinator.service", "from worker.service import Worker\n"),
    ("coordinator.sqp.optimizer", "from ...worker import pool\n"),
    ("worker.service", "from coordinator.sqp import EvalResult\n"),
    ("worker.service", "from deploy import local\n"),
    ("model.io.record", "from protocol.transport import open_session\n"),
    ("model.io.record", "from coordinator import checkpoint\n"),
    ("model.geometry", "import zenoh\n"),
    ("protocol.codec", "import pybullet as p\n"),
    ("coordinator.iterlog", "from mcap.writer import Writer\n"),
    ("model.io.cli", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from deploy.cli import main\n"),
])
def test_a_violation_is_reported(module, text):
    bad = _one(module, text)
    assert len(bad) == 1 and bad[0].startswith(module + ":"), bad


@pytest.mark.parametrize("module, text, is_pkg", [
    ("model.problem", "from .api import Evaluation\nfrom . import symmetry\n", False),
    ("model.io.record", "from protocol import mcap as mio\nfrom model import gait2354\n", False),
    ("model.io.report", "from .record import write_trajectory_mcap\n", False),
    ("coordinator.service", "from model.registry import make_problem\nfrom protocol import keys\n", False),
    ("coordinator.sqp", "from .optimizer import ask\n", True),  # a package's own modules
    ("coordinator.sqp.fd", "from ..checkpoint import atomic_write\nfrom .types import Batch\n", False),
    ("worker.evaluate", "from model.api import perturb\nfrom protocol import messages as m\n", False),
    ("deploy.local", "from worker.pool import Supervisor\nfrom model.io.record_run import record_run\n", False),
    ("protocol.transport", "import zenoh\n", False),
    ("model.body", "import pybullet as p\n", False),
])
def test_an_allowed_import_passes(module, text, is_pkg):
    assert _one(module, text, is_pkg) == []


def test_from_package_import_module_is_checked_as_that_module():
    # "from model import io" imports the module model.io, not just the package model
    sources = {"model.rollout": ("from model import io\n", False), "model.io": ("", True)}
    assert len(violations(sources)) == 1
