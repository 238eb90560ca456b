"""Chunked PPO with self behaviour cloning (seed 000, SPEC §1-2), top to bottom.

    loss = beta_t * (L_clip - c_ent * H) + c_v * L_value + c_bc * L_BC + beta_KL * KL(pi || pi_0)

with `beta_t = tanh(env_steps / T_warmup)`: the critic trains at full weight from the start,
warm-up only holds back the policy gradient. Each iteration the collector runs
`rollout_chunks` decisions of every active env (k actions each; k = h is chunk level, k = 1
action level — the same code), the successes short enough enter the self-BC buffer, chunk GAE
gives advantages, and `ppo_update` runs the epochs with the auxiliary losses. The parts have
their own modules: ppo_setup.py (inputs and assembly), rollout.py (collector), starts.py
(where episodes start), env_scheduler.py (which envs run), ppo_update.py (losses),
demo_buffer.py, lifecycle.py (run folder, logs, checkpoints, resume, final report).

Resume: checkpoints hold every stateful part. At an adaptive re-division (every
`env.reschedule_every` iterations) all active envs start fresh episodes, so a run resumed from
a checkpoint taken there is bit-identical to a straight run; from any other checkpoint the
interrupted episodes restart from their goals (identical in distribution). How often a run
checkpoints never changes what it learns.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
import torch

from chunkrl.algos.advantages import rollout_batch
from chunkrl.algos.lifecycle import RunLifecycle, finite_output, resumed_curve
from chunkrl.algos.ppo_config import PPOConfig
from chunkrl.algos.ppo_setup import (
    PPOInputs,
    PPOParts,
    build_parts,
    eval_episode_steps,
    load_inputs,
)
from chunkrl.algos.ppo_update import ppo_update
from chunkrl.algos.schedules import linear, ppo_weight
from chunkrl.algos.train_logging import ppo_scalars, throughput_probe
from chunkrl.core import EVAL_SEED_BASE
from chunkrl.eval import eval_venv, evaluate
from chunkrl.eval.report import eval_point

log = logging.getLogger(__name__)


def finetune(cfg: PPOConfig, halt_at: int | None = None) -> dict:
    """Run `chunkrl finetune`; `halt_at` (tests) stops after that iteration's checkpoint."""
    cfg.validate()
    inputs = load_inputs(cfg)  # a bad input fails here, before anything is written
    k = cfg.ppo.chunk or inputs.ac.chunk_size
    run = RunLifecycle(cfg, cfg.ppo.steps, f"ppo k={k}", halt_at=halt_at)
    demos = (inputs.demos_path,) if inputs.demos_path else ()  # e.g. the init's demos
    reads = demos if cfg.bc.enabled or cfg.starts.demo_starts > 0 else ()
    run.start(inputs=demos, reads=reads, unread=() if reads else ("bc.demos",))
    p = evals = None
    try:
        p = build_parts(cfg, inputs, k)
        evals = _Evaluations(cfg, inputs)
        progress = _Progress()
        resumed = run.resume({"policy": p.ac}, {"opt": p.opt}, p.gens)
        if resumed is not None:
            with run.reading_state():
                meta = resumed[0]
                progress.iteration, progress.env_steps = meta["iteration"], meta["env_steps"]
                progress.curve = resumed_curve(meta)
                sim = meta.get("sim", {})  # the simulator's time before the resumption
                progress.sim_ratios = list(sim.get("ratios", []))
                progress.sim_seconds = float(sim.get("seconds", 0.0))
                progress.sim_cpu_seconds = float(sim.get("cpu_seconds", 0.0))
                p.load_state(*resumed)
                if not p.scheduler.boundary(progress.iteration):
                    progress.restore = p.collector.parse_state(meta["collector"])
        run.open_logs(progress.env_steps)
        # a resumed run's generators are where the checkpoint left them: the probe (an ACT in
        # train mode draws dropout masks) must not move them
        keep_rng = torch.random.fork_rng(devices=[], enabled=resumed is not None)
        with run.clock.phase("probe"), run.stops_on_non_finite("the throughput probe"), keep_rng:
            # ~2 000 env steps, never more than a quarter of a short run's own budget
            progress.raw_sps = throughput_probe(p.venv, p.ac, k, min(2_000, cfg.ppo.steps // 4))
        halted = _train(cfg, run, p, inputs, evals, progress)
        if halted is not None:
            return halted
        p.venv.close()  # the final evaluation has the cores to itself
        out = _finish(cfg, run, p, inputs, evals, k, progress.env_steps, progress.curve)
    except BaseException:
        run.close()  # logs flushed; the last checkpoint on disk is the last good state
        raise
    finally:
        if p is not None:
            p.venv.close()
        if evals is not None:
            evals.close()
    ratio = float(np.median(progress.sim_ratios)) if progress.sim_ratios else None
    return {
        **out,
        "raw_sps": progress.raw_sps,
        "rollout_over_sim_time": ratio,
        # the busiest worker's simulator time over all rollouts (resets included): what the
        # training env steps would take with nothing but the simulator running
        "rollout_sim_seconds": progress.sim_seconds,
        "rollout_sim_cpu_seconds": progress.sim_cpu_seconds,  # the same in CPU time
        "iterations": progress.iteration,
    }


@dataclass
class _Progress:
    iteration: int = 0
    env_steps: int = 0
    curve: dict = field(default_factory=lambda: {"train": [], "eval": []})
    restore: dict | None = None
    """A resumed run's interrupted episodes (when it resumes between two re-divisions)."""
    raw_sps: float = 0.0
    sim_ratios: list = field(default_factory=list)
    sim_seconds: float = 0.0
    sim_cpu_seconds: float = 0.0


def _train(cfg: PPOConfig, run, p: PPOParts, inputs: PPOInputs, evals, s: _Progress):
    """The iterations: collect, admit to the buffer, advantages, update, log, evaluate,
    checkpoint. Returns the halt result when `halt_at` stops it."""
    curve, every = s.curve, cfg.eval.every
    if not curve["eval"] and every:
        with run.clock.phase("eval"):
            curve["eval"].append(eval_point(evals(p.ac, cfg.eval.episodes), 0))
        run.log({"eval/success": curve["eval"][0]["success"]}, 0)  # the curve's first point
    next_eval = (s.env_steps // every + 1) * every if every else None
    first = True
    while s.env_steps < cfg.ppo.steps:
        with run.clock.phase("rollout"):  # (re)starting episodes is env time too
            _start_episodes(run, p, inputs, s.iteration, s.env_steps, s.restore, first)
        first = False
        if cfg.ppo.anneal_lr:
            for group, lr in zip(p.opt.param_groups, (cfg.ppo.actor_lr, cfg.ppo.critic_lr)):
                group["lr"] = linear(lr, 0.0, s.env_steps, cfg.ppo.steps)
        where = f"iteration {s.iteration + 1}"
        with run.clock.phase("rollout"), run.stops_on_non_finite(where):
            rollout, ends = p.collector.collect(p.ac, cfg.ppo.rollout_chunks)
        for e in ends:
            if not e.start.from_demo:  # a demo start only teaches its curriculum
                p.scheduler.record(e.task, e.success)
            if cfg.bc.enabled and cfg.bc.grow:
                p.buffer.add_trajectory(e.task, e.success, e.length, e.obs, e.actions)
        s.env_steps += rollout.env_steps
        s.iteration += 1

        beta = ppo_weight(s.env_steps, cfg.ppo.warmup_steps)
        with run.updating(), run.stops_on_non_finite(where):
            batch, stats = _update(cfg, p, rollout, beta, s.iteration)
        run.check_finite(stats, where, weights=p.ac)

        s.sim_ratios.append(rollout.sim_wall / rollout.wall)
        s.sim_seconds += rollout.sim_wall
        s.sim_cpu_seconds += rollout.sim_cpu
        train = [e for e in ends if not e.start.from_demo]
        if train:
            curve["train"].append([s.env_steps, float(np.mean([e.success for e in train]))])
        scalars = ppo_scalars(
            stats, batch, rollout, ends, p, s.raw_sps, inputs.task_names, inputs.staged_reward
        )
        run.log({**scalars, "schedule/beta_ppo": beta, "schedule/beta_kl": p.kl.beta}, s.env_steps)
        run.log_time(s.env_steps)
        run.bar.set_postfix(succ=f"{scalars.get('train/success', float('nan')):.2f}")
        run.bar.update(rollout.env_steps)
        if next_eval is not None and next_eval <= s.env_steps < cfg.ppo.steps:
            with run.clock.phase("eval"):
                point = eval_point(evals(p.ac, cfg.eval.episodes), s.env_steps)
            curve["eval"].append(point)
            run.log({"eval/success": point["success"]}, s.env_steps)
            next_eval = (s.env_steps // every + 1) * every  # as a resumed run computes it
        if run.checkpoint_due(s.iteration) or s.env_steps >= cfg.ppo.steps:
            if not finite_output(p.ac.mean, batch["obs"][:64]):
                run.stop_non_finite("policy mean after the update", where)
            meta, extra = p.state()
            meta.update(iteration=s.iteration, env_steps=s.env_steps, curve=curve)
            meta["sim"] = {
                "ratios": s.sim_ratios,
                "seconds": s.sim_seconds,
                "cpu_seconds": s.sim_cpu_seconds,
            }
            policy_extra = {"env_steps": s.env_steps, **_recorded(cfg, inputs)}
            run.save({"policy": p.ac}, {"opt": p.opt}, p.gens, meta, extra, p.ac, policy_extra)
            if run.halted(s.iteration):
                return run.halt(s.iteration)
    return None


def _update(cfg: PPOConfig, p: PPOParts, rollout, beta: float, iteration: int):
    """Chunk GAE, then the PPO epochs with the auxiliary losses (and any BC-only steps)."""
    batch = rollout_batch(p.ac, rollout, cfg.ppo.gamma, cfg.ppo.gae_lambda)
    p.kl.set_iteration(iteration - 1)
    if p.kl.beta > 0:
        batch["prior_mean"] = p.kl.prior_means(batch["obs"])
    stats = ppo_update(p.ac, p.opt, batch, cfg.ppo, beta, p.aux, p.gens["minibatch"])
    finite = all(np.isfinite(v) for v in stats.values())
    if p.self_bc is not None and cfg.bc.extra_steps and finite:
        stats.update(p.self_bc.extra_steps(p.ac, p.opt, cfg.bc.extra_steps, cfg.ppo.max_grad_norm))
    return batch, stats


def _start_episodes(run, p: PPOParts, inputs, iteration, env_steps, restore, first) -> None:
    """Fresh episodes where the env split changes (and at the start); on the first iteration
    of a run resumed between two changes, the interrupted episodes again."""
    if first and restore is not None:
        p.collector.restore(restore)
    elif first or p.scheduler.boundary(iteration):
        p.collector.begin(p.scheduler.reschedule())
        names = inputs.task_names
        run.log({f"task_envs/{names[t]}": c for t, c in p.scheduler.counts().items()}, env_steps)


class _Evaluations:
    """The deterministic policy on held-out goals, executing k actions per chunk, on envs
    built at the first evaluation and kept for the run's later ones."""

    def __init__(self, cfg: PPOConfig, inputs: PPOInputs):
        self.cfg, self.inputs, self.venv = cfg, inputs, None

    def __call__(self, ac, episodes: int):
        cfg, inputs = self.cfg, self.inputs
        if self.venv is None:  # one env per task: more change the batch, and the bits
            self.venv = eval_venv(
                ac,
                inputs.env_name,
                inputs.tasks,
                1,
                cfg.run.num_workers,
                eval_episode_steps(cfg, inputs.env_name),
                backend=cfg.run.backend,
                ray_address=cfg.run.ray_address,
            )
        results = evaluate(
            ac,
            inputs.env_name,
            episodes,
            tasks=inputs.tasks,
            executor_kwargs={"n_exec": cfg.ppo.chunk or ac.chunk_size},
            progress=False,
            venv=self.venv,
        )
        ac.train()
        return results

    def close(self) -> None:
        if self.venv is not None:
            self.venv.close()
            self.venv = None


def _recorded(cfg: PPOConfig, inputs: PPOInputs) -> dict:
    """Stored with every policy file: the demos, and how the run evaluates the policy, k
    actions a chunk (`chunkrl eval` takes it as its default)."""
    k = cfg.ppo.chunk or inputs.ac.chunk_size
    demos = str(inputs.demos_path.resolve()) if inputs.demos_path else None
    return {"dataset": demos, "executor": "open_loop", "n_exec": k}


def _finish(cfg, run, p: PPOParts, inputs: PPOInputs, evals, k: int, env_steps: int, curve):
    results = None
    if cfg.eval.final_episodes:
        with run.clock.phase("eval"):
            results = evals(p.ac, cfg.eval.final_episodes)
        curve["eval"].append(eval_point(results, env_steps))
    title = f"PPO k={k}{' + self-BC' if cfg.bc.enabled else ''} on {inputs.env_name}"
    out = run.finish(
        p.ac,
        {"env_steps": env_steps, **_recorded(cfg, inputs)},
        results,
        f"{title}, seed {cfg.run.seed}",
        {
            "env_steps": env_steps,
            "episodes_per_task": cfg.eval.final_episodes,
            "env": inputs.env_name,
            # how the evaluation ran, as `chunkrl eval` records it
            "tasks": list(inputs.tasks),
            "executor": "open_loop",
            "executor_kwargs": {"n_exec": k},
            "max_episode_steps": eval_episode_steps(cfg, inputs.env_name),
            "envs_per_task": 1,
            "seed_base": EVAL_SEED_BASE,
        },
        curve,
        env_steps,
    )
    return {**out, "history": curve["eval"], "env_steps": env_steps}
