"""Inference-time steering of chunk policies: executors (open/closed loop, temporal
ensembling, adaptive chunking, chunk EMA, replanning) decide which predicted actions run;
BID chooses among sampled chunks. Self-guidance lives in the diffusion sampler
(policies/diffusion.py); `steering.methods` names the combinations the CLI offers."""

from chunkrl.steering.bid import BIDSource
from chunkrl.steering.executors import (
    EXECUTORS,
    AdaptiveChunking,
    ChunkEMA,
    ClosedLoop,
    Executor,
    OpenLoop,
    Replan,
    TemporalEnsemble,
    make_executor,
)

__all__ = [
    "EXECUTORS",
    "AdaptiveChunking",
    "BIDSource",
    "ChunkEMA",
    "ClosedLoop",
    "Executor",
    "OpenLoop",
    "Replan",
    "TemporalEnsemble",
    "make_executor",
]
