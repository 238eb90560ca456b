"""Executors decide how much of each predicted chunk to run, for a batch of envs.

The rollout loop asks `needs_query()` which envs want a new chunk, calls the policy once for
all of them, hands the chunks to `update`, then runs `plan()` — up to `lengths[i]` actions
per env, as one vector-env call — and reports how many steps each env actually ran with
`advance`. Open loop plans a whole chunk per call (the simulator runs it without returning);
closed loop and temporal ensembling plan one step at a time.
"""

from __future__ import annotations

import numpy as np

from chunkrl.core.errors import ConfigError


class Executor:
    def __init__(self, num_envs: int, chunk_size: int, action_dim: int):
        self.num_envs, self.chunk_size, self.action_dim = num_envs, chunk_size, action_dim

    def reset(self, env_ids) -> None:
        raise NotImplementedError

    def needs_query(self) -> np.ndarray:
        raise NotImplementedError

    def update(self, env_ids: np.ndarray, chunks: np.ndarray) -> None:
        """New predictions `(len(env_ids), h, A)` made at the current step."""
        raise NotImplementedError

    def plan(self) -> tuple[np.ndarray, np.ndarray]:
        """Actions to run now `(N, h, A)` and how many of them, per env `(N,)`."""
        raise NotImplementedError

    def advance(self, steps: np.ndarray) -> None:
        raise NotImplementedError


class OpenLoop(Executor):
    """Run the first `n_exec` actions of each chunk, then query again (`n_exec = h`: pure
    chunking; `n_exec = 1`: closed loop)."""

    def __init__(self, num_envs: int, chunk_size: int, action_dim: int, n_exec: int | None = None):
        super().__init__(num_envs, chunk_size, action_dim)
        self.n_exec = chunk_size if n_exec is None else n_exec
        whole = isinstance(self.n_exec, (int, np.integer)) and not isinstance(self.n_exec, bool)
        if not whole or not 1 <= self.n_exec <= chunk_size:
            raise ConfigError(
                f"n_exec must be an integer in [1, {chunk_size}], got {self.n_exec!r}"
            )
        self.queue = np.zeros((num_envs, chunk_size, action_dim), np.float32)
        self.remaining = np.zeros(num_envs, np.int64)

    def reset(self, env_ids) -> None:
        self.remaining[env_ids] = 0

    def needs_query(self) -> np.ndarray:
        return self.remaining == 0

    def update(self, env_ids, chunks) -> None:
        self.queue[env_ids] = 0.0
        self.queue[env_ids, : self.n_exec] = chunks[:, : self.n_exec]
        self.remaining[env_ids] = self.n_exec

    def plan(self):
        return self.queue, self.remaining.copy()

    def advance(self, steps) -> None:
        steps = np.minimum(steps, self.remaining)
        for i in np.nonzero(steps)[0]:
            self.queue[i] = np.roll(self.queue[i], -int(steps[i]), axis=0)
        self.remaining -= steps


class ClosedLoop(OpenLoop):
    def __init__(self, num_envs: int, chunk_size: int, action_dim: int):
        super().__init__(num_envs, chunk_size, action_dim, n_exec=1)


class TemporalEnsemble(Executor):
    """ACT's temporal ensembling: query every step; the action for step t is the average of
    every stored chunk's prediction for t, weighted `exp(-m * i)` with `i = 0` the oldest."""

    def __init__(self, num_envs: int, chunk_size: int, action_dim: int, m: float = 0.01):
        super().__init__(num_envs, chunk_size, action_dim)
        self.m = m
        h = chunk_size
        # preds[i, j] is the chunk predicted j steps ago (j = 0 newest), aligned so that
        # preds[i, j, j] is its prediction for the current step.
        self.preds = np.zeros((num_envs, h, h, action_dim), np.float32)
        self.valid = np.zeros((num_envs, h), bool)

    def reset(self, env_ids) -> None:
        self.valid[env_ids] = False

    def needs_query(self) -> np.ndarray:
        return np.ones(self.num_envs, bool)

    def update(self, env_ids, chunks) -> None:
        self.preds[env_ids] = np.roll(self.preds[env_ids], 1, axis=1)
        self.valid[env_ids] = np.roll(self.valid[env_ids], 1, axis=1)
        self.preds[env_ids, 0] = chunks
        self.valid[env_ids, 0] = True

    def plan(self):
        h = self.chunk_size
        current = self.preds[:, np.arange(h), np.arange(h)]  # (N, h, A), j = age
        # weight exp(-m * i), i counted from the oldest slot (h - 1); the normalisation makes
        # that the same as counting from the oldest prediction held (ACT's i = 0), but for a
        # short history under a large m, whose weights underflow: those count from there
        age = np.arange(h)[None]
        exponent = np.broadcast_to(-self.m * (h - 1 - age), self.valid.shape)
        if self.m < 0:  # newer predictions weigh more: from the newest held one, no overflow
            held = np.where(self.valid, exponent, -np.inf)  # an env holding none: all zero
            newest = held.max(1, keepdims=True)
            exponent = held - np.where(np.isfinite(newest), newest, 0.0)
        w = np.exp(exponent) * self.valid
        short = w.sum(1) < 1e-12
        if short.any():  # only those rows: the others' weights could overflow here
            valid = self.valid[short]
            oldest = np.where(valid, age, -1).max(1, keepdims=True)
            w[short] = np.exp(-self.m * np.clip(oldest - age, 0, None)) * valid
        w = w / np.maximum(w.sum(1, keepdims=True), 1e-12)
        action = (current * w[..., None]).sum(1)
        out = np.zeros((self.num_envs, h, self.action_dim), np.float32)
        out[:, 0] = action
        return out, np.ones(self.num_envs, np.int64)

    def advance(self, steps) -> None:
        # A prediction older than h - 1 steps no longer covers the current step: roll drops it.
        pass


class _QueryEveryStep(Executor):
    """A queue of planned actions per env, a new chunk offered every step, one action run
    per step. Subclasses decide how a new chunk meets the queue (`merge`)."""

    def __init__(self, num_envs: int, chunk_size: int, action_dim: int):
        super().__init__(num_envs, chunk_size, action_dim)
        self.queue = np.zeros((num_envs, chunk_size, action_dim), np.float32)
        self.remaining = np.zeros(num_envs, np.int64)

    def reset(self, env_ids) -> None:
        self.remaining[env_ids] = 0

    def needs_query(self) -> np.ndarray:
        return np.ones(self.num_envs, bool)

    def planned(self, env_ids) -> tuple[np.ndarray, np.ndarray]:
        """The queued actions `(n, h, A)` and how many are valid, for `env_ids`."""
        return self.queue[env_ids].copy(), self.remaining[env_ids].copy()

    def merge(self, i: int, chunk: np.ndarray) -> None:
        raise NotImplementedError

    def update(self, env_ids, chunks) -> None:
        for i, chunk in zip(env_ids, chunks):
            if self.remaining[i] == 0:
                self.queue[i], self.remaining[i] = chunk, self.chunk_size
            else:
                self.merge(int(i), chunk)

    def plan(self):
        out = np.zeros_like(self.queue)
        out[:, 0] = self.queue[:, 0]
        return out, np.minimum(self.remaining, 1)

    def advance(self, steps) -> None:
        for i in np.nonzero(steps)[0]:
            self.queue[i] = np.roll(self.queue[i], -1, axis=0)
        self.remaining -= np.minimum(steps, self.remaining)


class AdaptiveChunking(_QueryEveryStep):
    """Adaptive chunking (So et al. 2025): keep the queue while the new chunk's first action
    agrees with it — cosine similarity of the two first actions, in normalised units
    (`(a - mean) / std`, the policy's action statistics), at least `tau` — and replace the
    whole queue with the new chunk when it does not (or when the queue has run out)."""

    def __init__(
        self, num_envs, chunk_size, action_dim, tau: float = 0.97, action_mean=0.0, action_std=1.0
    ):
        super().__init__(num_envs, chunk_size, action_dim)
        if not -1.0 <= tau <= 1.0:
            raise ConfigError(f"adaptive chunking tau must be in [-1, 1], got {tau}")
        self.tau = tau
        self.mean = np.asarray(action_mean, np.float32)
        self.std = np.asarray(action_std, np.float32)

    def similarity(self, a: np.ndarray, b: np.ndarray) -> float:
        a, b = (a - self.mean) / self.std, (b - self.mean) / self.std
        return float(a @ b / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-8))

    def merge(self, i, chunk) -> None:
        if self.similarity(self.queue[i, 0], chunk[0]) < self.tau:
            self.queue[i], self.remaining[i] = chunk, self.chunk_size


class Replan(_QueryEveryStep):
    """Closed loop that keeps each new chunk as the plan (what BID is coherent with)."""

    def merge(self, i, chunk) -> None:
        self.queue[i], self.remaining[i] = chunk, self.chunk_size


class ChunkEMA(_QueryEveryStep):
    """EMA of consecutive chunks: the queued plan becomes `lam * new + (1 - lam) * queued`
    where the queue still has actions, the new chunk beyond them (BID's `ema_sampler` weighs
    the queued plan by its `decay`: `decay = 1 - lam`, the same at 0.5)."""

    def __init__(self, num_envs, chunk_size, action_dim, lam: float = 0.5):
        super().__init__(num_envs, chunk_size, action_dim)
        if not 0.0 < lam <= 1.0:
            raise ConfigError(f"chunk EMA lambda must be in (0, 1], got {lam}")
        self.lam = lam

    def merge(self, i, chunk) -> None:
        n = int(self.remaining[i])
        mixed = chunk.copy()
        mixed[:n] = self.lam * chunk[:n] + (1 - self.lam) * self.queue[i, :n]
        self.queue[i], self.remaining[i] = mixed, self.chunk_size


EXECUTORS = {
    "open_loop": OpenLoop,
    "closed_loop": ClosedLoop,
    "temporal_ensemble": TemporalEnsemble,
    "adaptive": AdaptiveChunking,
    "ema": ChunkEMA,
    "replan": Replan,
}
NORMALISED_EXECUTORS = ("adaptive",)
"""Executors that compare actions in the policy's normalised units (evaluate passes its
action statistics)."""


def make_executor(name: str, num_envs: int, chunk_size: int, action_dim: int, **kwargs) -> Executor:
    if name not in EXECUTORS:
        raise ConfigError(f"unknown executor {name!r}; valid: {', '.join(EXECUTORS)}")
    return EXECUTORS[name](num_envs, chunk_size, action_dim, **kwargs)
