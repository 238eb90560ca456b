"""The Ray backend: the same trajectories as the process pool, and a run that survives a
killed actor (local Ray, started once for this module)."""

import json
import logging
import os
import signal
import sys
import threading
import time

import gymnasium as gym
import numpy as np
import pytest
import ray  # in the test extra
import torch
from test_ppo import _ppo, weak_bc  # noqa: F401  (weak_bc: the fixture)

from chunkrl.algos import finetune
from chunkrl.core import EnvError, WorkerDiedError
from chunkrl.core.io import load_tensors
from chunkrl.envs import ChunkVecEnv, ResetSpec, ray_backend, task_env_fns

# every test here runs in the first block (`slow` first): the Ray tests run together, and a
# pytest worker starts Ray for the ones it gets and stops it after them
pytestmark = pytest.mark.slow


@pytest.fixture(scope="module", autouse=True)
def local_ray():
    yield
    ray.shutdown()


def _trajectory(venv, kill_at=None, kill=None) -> list[np.ndarray]:
    """Observations and rewards of 24 seeded chunk steps with auto-resets on fresh seeds."""
    rng = np.random.default_rng(0)
    n = venv.num_envs
    out = [venv.reset_envs(list(range(n)), [ResetSpec(s) for s in range(1, n + 1)])]
    for t in range(24):
        if t == kill_at:
            kill(venv)
        step = venv.step(
            rng.uniform(-1, 1, (n, 4, 4)).astype(np.float32),
            next_reset=[ResetSpec(100 + 10 * t + i) for i in range(n)],
        )
        out += [step.obs, step.rewards, step.done]
    return out


def _sigkill(g):
    def kill(venv):
        os.kill(venv.worker_pid(g), signal.SIGKILL)

    return kill


def test_ray_actors_give_the_process_pools_trajectories_even_when_one_is_killed(caplog):
    fns = task_env_fns("metaworld/mt10", ["reach-v3", "push-v3"], 2, max_episode_steps=30)
    with ChunkVecEnv(fns, num_workers=2) as pool:
        expected = _trajectory(pool)
    with ChunkVecEnv(fns, num_workers=2, backend="ray") as actors:
        assert all(np.array_equal(a, b) for a, b in zip(_trajectory(actors), expected))
        with caplog.at_level(logging.WARNING, logger="chunkrl.envs.vector"):
            got = _trajectory(actors, kill_at=9, kill=_sigkill(1))  # episodes in flight
        assert actors.restarts == 1
    assert all(np.array_equal(a, b) for a, b in zip(got, expected))
    assert any("worker 1" in r.message and "replacing it" in r.message for r in caplog.records)


def test_a_finetune_run_on_ray_survives_a_killed_actor(
    weak_bc,  # noqa: F811
    tmp_path,
    monkeypatch,
    caplog,
):
    """Killed during a chunk call mid-rollout, the actor is replaced and its envs' episodes
    re-run: the run ends with the same env steps and the same weights as the process pool's."""
    groups = {"env": {"envs_per_task": 4}, "ppo": {"steps": 800}}
    pool = finetune(_ppo(weak_bc, tmp_path / "pool", run={"num_workers": 2}, **groups))
    calls = {"n": 0}
    real_step = ChunkVecEnv.step

    def step(self, *args, **kw):
        calls["n"] += 1
        if calls["n"] == 30:  # in the second iteration's rollout, while the actor works
            pid = self.worker_pid(0)
            threading.Timer(0.002, os.kill, (pid, signal.SIGKILL)).start()
        return real_step(self, *args, **kw)

    monkeypatch.setattr(ChunkVecEnv, "step", step)
    run = {"num_workers": 2, "backend": "ray"}
    with caplog.at_level(logging.WARNING, logger="chunkrl.envs.vector"):
        got = finetune(_ppo(weak_bc, tmp_path / "ray", run=run, **groups))
    restarts = [r.message for r in caplog.records if "replaced" in r.message]
    assert restarts and "worker 0" in restarts[0], [r.message for r in caplog.records]
    assert got["env_steps"] == pool["env_steps"]
    a, b = load_tensors(pool["policy"])[0], load_tensors(got["policy"])[0]
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0)


def test_cli_eval_and_finetune_take_the_ray_backend(weak_bc, tmp_path):  # noqa: F811
    from chunkrl.cli import main

    common = ["--run.num-workers", "2", "--run.backend", "ray", "--run.no-progress"]
    args = ["finetune", "--init", str(weak_bc), "--run.run-dir", str(tmp_path / "f"), *common]
    args += ["--env.tasks", "reach-v3", "--env.envs-per-task", "2", "--ppo.steps", "200"]
    args += ["--eval.every", "0", "--eval.final-episodes", "1", "--env.task-sampling", "uniform"]
    args += ["--eval.max-episode-steps", "100"]
    assert main(args) == 0
    assert json.loads((tmp_path / "f/config.json").read_text())["run"]["backend"] == "ray"
    args = ["eval", "--checkpoint", str(weak_bc), "--episodes", "2", "--tasks", "reach-v3"]
    args += ["--backend", "ray", "--out", str(tmp_path / "e"), "--no-progress"]
    args += ["--max-episode-steps", "100"]
    assert main(args) == 0
    assert json.loads((tmp_path / "e/results.json").read_text())["summary"]["mean"]["episodes"] == 2


class _CrashingEnv(gym.Env):
    """Kills its own process at the 3rd step of every episode: a fault a restart cannot cure."""

    observation_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    action_space = gym.spaces.Box(-1.0, 1.0, (1,), np.float32)
    task, task_index = "crash", 0

    def reset(self, *, seed=None, options=None):
        self.t = 0
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        if self.t == 3:
            os._exit(1)
        return np.zeros(1, np.float32), 0.0, False, False, {"success": False}


def test_an_actor_that_dies_on_every_try_stops_the_run():
    module = sys.modules[__name__]
    ray.cloudpickle.register_pickle_by_value(module)  # the Ray workers lack tests/
    try:
        with ChunkVecEnv([_CrashingEnv] * 2, num_workers=1, backend="ray") as venv:
            venv.reset_envs([0, 1], [ResetSpec(0), ResetSpec(1)])
            venv.step(np.zeros((2, 2, 1), np.float32))
            with pytest.raises(WorkerDiedError, match="the same call 4 times in a row"):
                venv.step(np.zeros((2, 2, 1), np.float32))
            assert venv.restarts == 3
    finally:
        ray.cloudpickle.unregister_pickle_by_value(module)


class _HangingEnv(_CrashingEnv):
    """Hangs at the 3rd step of every episode (a deadlocked simulator, a frozen node)."""

    def step(self, action):
        self.t += 1
        if self.t == 3:
            time.sleep(3600)
        return np.zeros(1, np.float32), 0.0, False, False, {"success": False}


def test_an_actor_that_stops_answering_is_replaced_then_stops_the_run(monkeypatch, caplog):
    monkeypatch.setattr(ray_backend, "REPLY_TIMEOUT_S", 1.0)
    module = sys.modules[__name__]
    ray.cloudpickle.register_pickle_by_value(module)
    try:
        with ChunkVecEnv([_HangingEnv] * 2, num_workers=1, backend="ray") as venv:
            venv.reset_envs([0, 1], [ResetSpec(0), ResetSpec(1)])
            venv.step(np.zeros((2, 2, 1), np.float32))
            with caplog.at_level(logging.WARNING, logger="chunkrl.envs.vector"):
                with pytest.raises(WorkerDiedError, match="no reply in 1 s, the same call 4"):
                    venv.step(np.zeros((2, 2, 1), np.float32))
            assert venv.restarts == 3
    finally:
        ray.cloudpickle.unregister_pickle_by_value(module)
    assert any("sent no reply in 1 s: replacing it" in r.message for r in caplog.records)


def test_an_actor_that_cannot_start_says_why_in_one_line(monkeypatch):
    import ray

    killed, kill = [], ray.kill
    monkeypatch.setattr(ray, "kill", lambda actor, **kw: (killed.append(actor), kill(actor, **kw)))
    with pytest.raises(EnvError, match="could not start: .*No module named 'test_ray'"):
        ChunkVecEnv([_CrashingEnv], num_workers=1, backend="ray")  # pickled by reference
    assert len(killed) == 1  # its actor is not left running
