"""Inference-time execution of chunks: open/closed loop, temporal ensembling (later:
adaptive chunking, EMA, diffusion self-guidance, BID)."""

from chunkrl.steering.executors import (
    EXECUTORS,
    ClosedLoop,
    Executor,
    OpenLoop,
    TemporalEnsemble,
    make_executor,
)

__all__ = ["EXECUTORS", "ClosedLoop", "Executor", "OpenLoop", "TemporalEnsemble", "make_executor"]
