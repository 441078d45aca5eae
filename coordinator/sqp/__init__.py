"""The SQP optimizer as ask/tell over one immutable state value (the method: optimizer.py).

The public names are gathered here, so callers write ``from coordinator import sqp`` and
``sqp.init / sqp.ask / sqp.tell / sqp.result``; the modules behind them are internal.
"""
from .config import HESSIANS, OptConfig
from .convergence import extend, stationarity
from .optimizer import ask, init, result, summary, tell
from .types import STATIONARITY_TESTS, Batch, EvalResult, OptResult, OptState, Phase, Request, Status, batch_key

__all__ = ["HESSIANS", "STATIONARITY_TESTS", "Batch", "EvalResult", "OptConfig", "OptResult", "OptState",
           "Phase", "Request", "Status", "ask", "batch_key", "extend", "init", "result", "stationarity", "summary", "tell"]
