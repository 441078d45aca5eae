"""What a biomechanist would run instead: OpenSim's forward simulation of the same model over
the same half cycle, timed in the same process as our rollout (`gaitopt bench rollout --peer
opensim`).

The model is gait2354 itself (model/data/gait2354_simbody.osim, a verbatim copy of the OpenSim
model gaitopt's JSON was converted from; CC BY 3.0, see NOTICE): 23 DOF, 54 Thelen 2003 muscles,
no contact (gait2354 has none), in its default pose and default muscle states, integrated by
OpenSim's Manager with its default integrator at accuracy 1e-3 for ``duration_s`` (0.56 s). That
is less work than our rollout (no contact, no metabolics, no ligaments), so the ratio is
conservative. OpenSim is an optional extra: ``pip install 'gaitopt[peer]'`` (the PyPI wheel
``opensim``, CPython 3.11 manylinux x86_64, numpy >= 2.1).
"""
from __future__ import annotations

import time
from importlib import resources

INSTALL_HINT = ("OpenSim is not installed in this environment: pip install 'gaitopt[peer]' "
                "(or: .venv/bin/pip install opensim; the PyPI wheel exists for CPython 3.11 on manylinux x86_64)")


def default_model_path() -> str:
    """Path of the shipped gait2354_simbody.osim."""
    return str(resources.files("model.data").joinpath("gait2354_simbody.osim"))


def opensim_forward_cpu_s(duration_s: float = 0.56, model_path: str | None = None,
                          accuracy: float = 1e-3) -> dict:
    """CPU s (process time) of one OpenSim forward simulation over ``duration_s`` s; the model
    is loaded and its system built before the clock starts. Returns {"cpu_s", "engine",
    "model", "accuracy", "duration_s", "final_time_s"} or {"error": why} if OpenSim is missing."""
    try:
        import opensim
    except ImportError:
        return {"engine": "opensim", "error": INSTALL_HINT}
    # OpenSim logs model building and integration to stdout; that would break --json output
    opensim.Logger.setLevelString("error")
    path = model_path or default_model_path()
    model = opensim.Model(path)
    state = model.initSystem()
    manager = opensim.Manager(model)
    manager.setIntegratorAccuracy(accuracy)
    state.setTime(0.0)
    manager.initialize(state)
    t0 = time.process_time()
    end = manager.integrate(duration_s)
    cpu = time.process_time() - t0
    return {"engine": "opensim", "version": getattr(opensim, "__version__", "") or opensim.GetVersion(),
            "model": path.rsplit("/", 1)[-1], "accuracy": accuracy, "duration_s": duration_s,
            "final_time_s": float(end.getTime()), "cpu_s": cpu}


def peer_forward_cpu_s(name: str, duration_s: float) -> dict:
    """Dispatch on the peer's name (only "opensim")."""
    if name != "opensim":
        raise ValueError(f"unknown peer {name!r} (known: opensim)")
    return opensim_forward_cpu_s(duration_s)


__all__ = ["opensim_forward_cpu_s", "peer_forward_cpu_s", "default_model_path", "INSTALL_HINT"]
