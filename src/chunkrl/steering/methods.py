"""Steering methods by name, combinable with "+": `sg`, `ac`, `ema`, `bid`.

`sg` (self-guidance) changes how a diffusion policy samples; `ac` (adaptive chunking),
`ema` (chunk EMA) and `bid` (Bidirectional Decoding, with the `replan` executor) decide
which sampled actions run, so at most one of those three. `sg+ac` is So et al.'s method.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from chunkrl.core.errors import ConfigError

METHODS = ("sg", "ac", "ema", "bid")
_EXECUTOR_OF = {"ac": "adaptive", "ema": "ema", "bid": "replan"}


@dataclass
class SteeringConfig:
    """Inference-time steering (`chunkrl eval --steer sg+ac --sg-weight 0.3 --ac-tau 0.99`)."""

    steer: str = ""
    """Methods joined by "+": sg, ac, ema, bid ("" : none, the executor alone)."""
    sg_weight: float = 0.3
    """Self-guidance weight w (best measured on Push-T with DDPM-30, BENCHMARKS.md; from w = 1
    up, the paper's stochastic Push-T value 2.23 included, these policies fail)."""
    ac_tau: float = 0.99
    """Adaptive chunking's cosine-similarity threshold (best measured on Push-T with DDPM-30;
    the paper's: 0.97 closed loop, 0.99 open loop)."""
    ema_lambda: float = 0.5
    bid_samples: int = 15
    """BID: chunks sampled from the policy (and as many from the weak one) per step."""
    bid_rho: float = 0.5
    """BID: decay of backward coherence over the planned steps (the reference's `decay`)."""
    bid_modes: int = 3
    """BID: with a plan, the `bid_samples // bid_modes` most coherent samples stay."""


@dataclass
class SteeringPlan:
    executor: str | None
    """The executor the methods need (None: the caller's)."""
    executor_kwargs: dict = field(default_factory=dict)
    sampling: dict = field(default_factory=dict)
    """Settings for the policy's `set_sampling` (self-guidance)."""
    bid: bool = False


def parse_methods(steer: str) -> list[str]:
    names = [m.strip() for m in steer.split("+") if m.strip()] if steer else []
    unknown = [m for m in names if m not in METHODS]
    if unknown:
        raise ConfigError(f"steer: unknown method {unknown[0]!r}; valid: {', '.join(METHODS)}")
    executors = [m for m in names if m in _EXECUTOR_OF]
    if len(executors) > 1:
        raise ConfigError(
            f"steer: {' and '.join(executors)} both choose the executed actions; pick one"
        )
    return names


def plan_steering(cfg: SteeringConfig) -> SteeringPlan:
    names = parse_methods(cfg.steer)
    plan = SteeringPlan(None)
    for m in names:
        if m in _EXECUTOR_OF:
            plan.executor = _EXECUTOR_OF[m]
    if "ac" in names:
        plan.executor_kwargs = {"tau": cfg.ac_tau}
    if "ema" in names:
        plan.executor_kwargs = {"lam": cfg.ema_lambda}
    if "sg" in names:
        if cfg.sg_weight < 0:
            raise ConfigError(f"sg_weight must be >= 0, got {cfg.sg_weight}")
        plan.sampling = {"sg_weight": cfg.sg_weight}
    plan.bid = "bid" in names
    return plan


def apply_sampling(policy, plan: SteeringPlan, asked_by: str = "steer sg") -> None:
    """Self-guidance (or a sampler setting: `asked_by` names the option in the error) needs
    a policy that samples by denoising (the diffusion family)."""
    if not plan.sampling:
        return
    if not hasattr(policy, "set_sampling"):
        raise ConfigError(
            f"{asked_by}: a {getattr(policy, 'family', type(policy).__name__)} policy does not "
            "sample by denoising; this needs a diffusion policy"
        )
    policy.set_sampling(**plan.sampling)
