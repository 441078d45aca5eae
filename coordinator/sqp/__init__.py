"""The SQP optimizer as ask/tell over one immutable state value (the method: optimizer.py).

The public names are gathered here, so callers write ``from coordinator import sqp`` and
``sqp.init / sqp.ask / sqp.tell / sqp.result``; the modules behind them are internal.
"""
from .optimizer import (
                        HESSIANS,
                        PHASES,
                        STATIONARITY_TESTS,
                        STATUSES,
                        Batch,
                        EvalResult,
                        OptConfig,
                        OptResult,
                        OptState,
                        Request,
                        ask,
                        batch_key,
                        init,
                        result,
                        stationarity,
                        summary,
                        tell,
)

__all__ = ["HESSIANS", "PHASES", "STATIONARITY_TESTS", "STATUSES", "Batch", "EvalResult",
           "OptConfig", "OptResult", "OptState", "Request", "ask", "batch_key", "init", "result",
           "stationarity", "summary", "tell"]
