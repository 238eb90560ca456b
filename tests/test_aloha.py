"""ALOHA suites, scripted experts, the ACT family and ACT-RL's trainable modes."""

import math

import numpy as np
import pytest
import torch

from chunkrl.algos.bc import BCConfig, BCEvalConfig, BCOptimConfig, BCPolicyConfig, train_bc
from chunkrl.algos.ppo_update import ppo_update
from chunkrl.algos.run_dir import RunConfig
from chunkrl.core import ConfigError
from chunkrl.data import make_chunk_windows, read_episodes
from chunkrl.data.collect import CollectConfig, collect_demos
from chunkrl.envs import ChunkVecEnv, ResetSpec, make_env, task_env_fns
from chunkrl.envs.aloha import OBS_SLICES, sample_object_pose, stage_and_strict
from chunkrl.eval import evaluate
from chunkrl.experts.aloha import AlohaExpert
from chunkrl.policies import ActorCritic, MLPChunkPolicy, MLPPolicyConfig, load_policy
from chunkrl.policies.act import ACTPolicy, ACTPolicyConfig

TOKENS = {k: list(v) for k, v in OBS_SLICES.items()}
LEFT, RIGHT = "vx300s_left/10_left_gripper_finger", "vx300s_right/10_right_gripper_finger"


def _act(chunk=5, cvae=True, seed=0, **kw) -> ACTPolicy:
    torch.manual_seed(seed)
    cfg = ACTPolicyConfig(
        obs_dim=51,
        action_dim=14,
        chunk_size=chunk,
        d_model=32,
        heads=2,
        enc_layers=1,
        ff_dim=64,
        latent_dim=4,
        cvae=cvae,
        token_slices=TOKENS,
        **kw,
    )
    return ACTPolicy(cfg)


@pytest.mark.parametrize("task", ["transfer_cube", "insertion"])
def test_scripted_expert_succeeds_strictly(task):
    env = make_env(f"aloha/{task}")
    for seed in (0, 1):
        expert = AlohaExpert(task)
        obs, _ = env.reset(seed=seed)
        stages = []
        for _ in range(400):
            obs, reward, term, trunc, info = env.step(expert.act(obs))
            stages.append(info["stage"])
            if term or trunc:
                break
        assert info["success"] and term and reward == 4.0, (task, seed)
        assert max(stages) == 4 and 250 < len(stages) < 400


def test_object_poses_are_per_env_and_seeded():
    # two workers, two envs each; the same seed gives the same pose in any worker, and an
    # env keeps its own pose while its neighbours reset to others (no shared BOX_POSE)
    fns = task_env_fns("aloha/insertion", envs_per_task=4)
    venv = ChunkVecEnv(fns, num_workers=2, autoreset=False)
    try:
        obs = venv.reset_envs([0, 1, 2, 3], [ResetSpec(seed=s) for s in (5, 6, 5, 7)])
        objects = obs[:, 35:49]
        np.testing.assert_allclose(objects[0], sample_object_pose("insertion", 5), atol=1e-6)
        np.testing.assert_array_equal(objects[0], objects[2])
        assert not np.allclose(objects[0], objects[1]) and not np.allclose(objects[1], objects[3])
        assert np.all(obs[:, 28:35] == 0) and np.all(obs[:, 49:] == [0, 1])  # no cube; one-hot
        again = venv.reset_envs([1], [ResetSpec(seed=6)])
        np.testing.assert_array_equal(again[0, 35:49], objects[1])
    finally:
        venv.close()


def test_strict_success_on_hand_made_contacts():
    peg_in = {("red_peg", "pin"), ("red_peg", RIGHT), ("socket-1", LEFT)}
    assert stage_and_strict("insertion", peg_in) == (4, True)
    knocked_in = {("red_peg", "pin"), ("socket-1", LEFT)}  # peg not held: gym-aloha's 4 only
    assert stage_and_strict("insertion", knocked_in) == (4, False)
    resting = peg_in | {("socket-2", "table")}
    assert stage_and_strict("insertion", resting) == (4, False)
    assert stage_and_strict("insertion", {("red_peg", RIGHT), ("socket-3", LEFT)}) == (2, False)
    both_hold = {("red_box", LEFT), ("red_box", RIGHT)}  # mid handover: gym-aloha's 4
    assert stage_and_strict("transfer_cube", both_hold) == (4, False)
    assert stage_and_strict("transfer_cube", {("red_box", LEFT)}) == (4, True)
    assert stage_and_strict("transfer_cube", {("red_box", LEFT), ("red_box", "table")}) == (
        3,
        False,
    )
    assert stage_and_strict("transfer_cube", {("red_box", RIGHT), ("red_box", "table")}) == (
        1,
        False,
    )


def test_act_shapes_and_deterministic_mean():
    policy = _act(chunk=6).eval()
    obs = torch.randn(3, 51)
    assert policy.mean(obs).shape == (3, 6, 14)
    assert torch.equal(policy.mean(obs), policy.mean(obs))  # z = 0 at inference
    assert policy.predict(obs.numpy()).shape == (3, 6, 14)
    # one token per observation group plus the latent
    assert policy.tokens(policy.encode_obs(obs), torch.zeros(3, 4)).shape == (3, 7, 32)


def test_act_kl_term_matches_the_closed_form(monkeypatch):
    policy = _act(chunk=4, kl_weight=2.0)
    mu = torch.tensor([[0.5, -1.0, 0.0, 2.0], [0.0, 0.0, 0.0, 0.0]])
    logvar = torch.tensor([[0.0, math.log(4.0), -1.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    monkeypatch.setattr(policy, "posterior", lambda *a: (mu, logvar))
    batch = {
        "obs": torch.randn(2, 51),
        "actions": torch.randn(2, 4, 14),
        "mask": torch.ones(2, 4, dtype=torch.bool),
    }
    # KL(N(mu, s^2) || N(0, 1)) = (s^2 + mu^2 - 1 - log s^2) / 2 per dim, summed, batch-mean
    row0 = 0.5 * ((1 + 0.25 - 1 - 0) + (4 + 1 - 1 - math.log(4)) + (math.exp(-1) + 1 - 1))
    row0 += 0.5 * (1 + 4 - 1 - 0)
    terms = policy.loss_terms(batch)
    assert terms["kl"].item() == pytest.approx(2.0 * row0 / 2, rel=1e-5)


def test_act_loss_ignores_padding():
    policy = _act(chunk=4, cvae=False).eval()
    obs = torch.randn(2, 51)
    actions = torch.randn(2, 4, 14)
    mask = torch.tensor([[True, True, False, False], [True, True, True, True]])
    base = policy.loss({"obs": obs, "actions": actions, "mask": mask})
    actions[0, 2:] += 100.0  # padded steps change: the loss must not
    assert policy.loss({"obs": obs, "actions": actions, "mask": mask}).item() == pytest.approx(
        base.item()
    )


@pytest.fixture(scope="module")
def cube_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("aloha") / "cube.h5"
    collect_demos(
        CollectConfig(env="aloha/transfer_cube", out=out, episodes_per_task=2, num_workers=0)
    )
    return out


def test_collect_keeps_strict_successes(cube_demos):
    episodes, meta = read_episodes(cube_demos)
    assert len(episodes) == 2 and meta["max_steps"] == 400
    assert all(e.success and e.dones[-1] and e.obs.shape[1] == 51 for e in episodes)


def test_tiny_act_bc_loss_falls_and_runs_with_every_executor(cube_demos, tmp_path):
    cfg = BCConfig(
        dataset=cube_demos,
        run=RunConfig(run_dir=tmp_path / "bc", seed=0, num_workers=0),
        policy=BCPolicyConfig(family="act", chunk_size=10),
        optim=BCOptimConfig(steps=80, batch_size=32, lr=1e-3),
        eval=BCEvalConfig(episodes=0),
        log_every=20,
    )
    cfg.policy.act.d_model, cfg.policy.act.heads, cfg.policy.act.enc_layers = 32, 2, 1
    cfg.policy.act.ff_dim = 64
    out = train_bc(cfg)
    policy = load_policy(out["policy"]).eval()
    assert isinstance(policy, ACTPolicy) and policy.config.token_slices["scene"] == [28, 51]
    torch.manual_seed(0)
    fresh = ACTPolicy(policy.config).eval()  # the same network before training
    fresh.normalizer.load_state_dict(policy.normalizer.state_dict())
    windows = make_chunk_windows(read_episodes(cube_demos)[0], 10)
    obs, actions, mask = windows.sample(256, torch.Generator().manual_seed(1))

    def l1(p):  # the inference chunk (z = 0) against the demos
        err = (p.mean(obs) - p.normalizer.normalize_actions(actions)).abs()
        return (err * mask[..., None]).sum().item() / (mask.sum().item() * 14)

    with torch.no_grad():
        assert l1(policy) < 0.7 * l1(fresh), (l1(fresh), l1(policy))
    for executor in ("open_loop", "temporal_ensemble"):
        res = evaluate(
            policy,
            "aloha/transfer_cube",
            1,
            executor=executor,
            num_workers=0,
            max_episode_steps=30,
            progress=False,
        )
        assert res[0].length == 30 and res[0].queries == (3 if executor == "open_loop" else 30)


def _fake_batch(n=16, k=4):
    g = torch.Generator().manual_seed(0)
    return {
        "obs": torch.randn(n, 51, generator=g),
        "chunks": torch.randn(n, k, 14, generator=g),
        "logp": torch.full((n,), -50.0),
        "values": torch.zeros(n),
        "adv": torch.randn(n, generator=g),
        "ret": torch.randn(n, generator=g),
    }


class _Core:
    epochs, minibatch_size, clip, value_clip, ent_coef, vf_coef = 2, 8, 0.1, None, 0.0, 0.5
    max_grad_norm, target_kl = 0.5, None


def _update(ac, batch):
    opt = torch.optim.Adam(
        [{"params": ac.actor_parameters(), "lr": 1e-3}, {"params": ac.critic_parameters()}],
        lr=1e-2,
    )
    with torch.no_grad():  # sampled by this policy: every ratio starts at 1
        batch = {**batch, "logp": ac.log_prob(batch["obs"], batch["chunks"])}
    cache = ac.frozen_output(batch["obs"])
    if cache is not None:
        batch = {**batch, "cache": cache}
    ppo_update(ac, opt, batch, _Core, 1.0, [], torch.Generator().manual_seed(0))


def test_log_std_only_act_rl_leaves_the_mean_unchanged():
    ac = ActorCritic(_act(chunk=4), trainable="heads").train()
    batch = _fake_batch()
    mean0 = ac.mean(batch["obs"]).clone()
    weights0 = {k: v.clone() for k, v in ac.policy.state_dict().items()}
    log_std0 = ac.gaussian.log_std.detach().clone()
    _update(ac, batch)
    assert torch.equal(ac.mean(batch["obs"]), mean0)
    assert all(torch.equal(v, weights0[k]) for k, v in ac.policy.state_dict().items())
    assert not torch.equal(ac.gaussian.log_std, log_std0)  # only the spread could move


@pytest.mark.parametrize("mode", ["action_head", "residual"])
def test_act_rl_modes_move_the_mean_and_keep_the_backbone(mode):
    ac = ActorCritic(_act(chunk=4), trainable=mode).train()
    batch = _fake_batch()
    mean0 = ac.mean(batch["obs"]).detach().clone()
    torch.testing.assert_close(mean0, ac.policy.mean(batch["obs"]).detach())  # starts as ACT
    encoder0 = {k: v.clone() for k, v in ac.policy.encoder.state_dict().items()}
    # the cache stands in for the frozen part exactly
    cache = ac.frozen_output(batch["obs"])
    torch.testing.assert_close(ac.mean(batch["obs"], cache), ac.mean(batch["obs"]))
    _update(ac, batch)
    assert not torch.allclose(ac.mean(batch["obs"]), mean0)
    assert all(torch.equal(v, encoder0[k]) for k, v in ac.policy.encoder.state_dict().items())


def test_action_head_mode_needs_a_family_that_names_one():
    mlp = MLPChunkPolicy(MLPPolicyConfig(obs_dim=5, action_dim=2, chunk_size=3, hidden=(8,)))
    with pytest.raises(ConfigError, match="names no action head"):
        ActorCritic(mlp, trainable="action_head")


def test_reset_replays_a_demo_prefix():
    env = make_env("aloha/transfer_cube")
    expert = AlohaExpert("transfer_cube")
    obs, _ = env.reset(seed=3)
    actions = []
    for _ in range(30):
        actions.append(expert.act(obs))
        obs, *_ = env.step(actions[-1])
    start, _ = env.reset(seed=3, options={"replay_actions": np.stack(actions)})
    np.testing.assert_array_equal(start, obs)  # the same state, and the episode counts from 0
    assert env.reset(seed=3, options={"replay_actions": None})[0][:14].tolist() != obs[:14].tolist()


def test_a_diverged_physics_step_ends_the_episode_not_the_run(caplog):
    env = make_env("aloha/insertion").unwrapped
    obs, _ = env.reset(seed=0)
    env.sim.physics.data.qvel[:] = 1e20  # what an RL policy's targets did once (mjWARN_BADQACC)
    after, reward, terminated, truncated, info = env.step(obs[:14])
    assert info["physics_error"] and truncated and not terminated and reward == 0.0
    assert "aloha/insertion seed 0: the physics diverged at step 1" in caplog.text
    np.testing.assert_array_equal(after, obs)  # the last valid observation, finite
    again, _ = env.reset(seed=0)
    np.testing.assert_array_equal(again, obs)
    *_, info = env.step(again[:14])
    assert "physics_error" not in info


def test_the_vector_env_reports_which_episode_a_physics_error_cut_off():
    venv = ChunkVecEnv(task_env_fns("aloha/insertion", envs_per_task=2), num_workers=0)
    try:
        obs = venv.reset_envs([0, 1], [ResetSpec(seed=0), ResetSpec(seed=1)])
        venv._groups.groups[0].envs[1].unwrapped.sim.physics.data.qvel[:] = 1e20
        out = venv.step(np.repeat(obs[:, None, :14], 3, axis=1))
        assert out.truncated.tolist() == [False, True] and out.steps.tolist() == [3, 1]
        assert out.episode_physics_error.tolist() == [False, True]
        out = venv.step(np.repeat(out.obs[:, None, :14], 3, axis=1))  # env 1 auto-reset
        assert not out.episode_physics_error.any() and not out.done.any()
    finally:
        venv.close()


def test_diffusion_trains_and_evaluates_on_aloha(cube_demos, tmp_path, tiny_unet):
    cfg = BCConfig(
        dataset=cube_demos,
        run=RunConfig(run_dir=tmp_path / "dp", seed=0, num_workers=0),
        policy=BCPolicyConfig(family="diffusion", chunk_size=8, diffusion=tiny_unet),
        optim=BCOptimConfig(steps=20, batch_size=16),
        eval=BCEvalConfig(episodes=0),
        log_every=10,
    )
    policy = load_policy(train_bc(cfg)["policy"]).eval()
    assert policy.config.obs_dim == 3 * 51 and policy.config.denoiser == "unet"
    res = evaluate(
        policy,
        "aloha/transfer_cube",
        1,
        executor="ema",
        num_workers=0,
        max_episode_steps=6,
        progress=False,
        perturb=1.0,
    )
    assert res[0].length == 6 and res[0].evaluations == 6 * 10


def test_act_refuses_task_heads_and_a_negative_kl_weight():
    """ACT has one action head for all tasks: task heads would be silently ignored."""
    with pytest.raises(ConfigError, match="^policy.task_heads: the ACT family has one action head"):
        _act(task_heads=True, tasks=("transfer_cube", "insertion"))
    for bad in (-1.0, float("nan"), float("inf")):  # inf: NaN losses at the first update
        with pytest.raises(ConfigError, match="policy.kl_weight must be a finite number >= 0"):
            _act(kl_weight=bad)


def test_an_act_trained_whole_by_ppo_runs_without_dropout():
    """Two dropout masks (collection, update) made PPO's ratio noise before any step: clip
    fraction 1.0 for an ACT with `trainable all`. The family now runs as at inference."""
    from chunkrl.algos.ppo_update import ppo_losses
    from chunkrl.policies import GaussianChunkHead

    act = _act(dropout=0.5)
    ac = ActorCritic(act, init_log_std=-4.0, trainable="all").train()
    assert ac.value_head.training and not act.training
    obs = torch.randn(16, 51)
    with torch.no_grad():
        dist = ac.distribution(obs, 5)
        chunks = dist.sample()
        logp, values = GaussianChunkHead.log_prob(dist, chunks), ac.value(obs)
    out = ppo_losses(ac, obs, chunks, logp, values, torch.randn(16), values, 0.2, None)
    assert out["clipfrac"] == 0.0 and abs(out["approx_kl"]) < 1e-6
    assert any(p.requires_grad for p in act.parameters())  # still trained, just no dropout


def test_act_rl_finetunes_end_to_end_with_the_kl_anchor(cube_demos, tmp_path):
    """`finetune` from a saved ACT on ALOHA with a residual and the KL anchor on: the ACT's
    own weights come back bit for bit, the residual has moved, and the run logs the staged
    reward's stage and the anchor's KL."""
    from dataclasses import replace

    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    from chunkrl.algos import PPO_PRESETS, finetune
    from chunkrl.core.io import load_tensors

    cfg = BCConfig(
        dataset=cube_demos,
        run=RunConfig(run_dir=tmp_path / "act", seed=0, num_workers=0, progress=False),
        policy=BCPolicyConfig(family="act", chunk_size=10),
        optim=BCOptimConfig(steps=20, batch_size=16),
        eval=BCEvalConfig(episodes=0),
    )
    cfg.policy.act.d_model, cfg.policy.act.heads, cfg.policy.act.enc_layers = 32, 2, 1
    cfg.policy.act.ff_dim = 64
    init = train_bc(cfg)["policy"]
    rl = PPO_PRESETS["aloha-residual"]
    rl = replace(
        rl,
        init=init,
        run=replace(rl.run, run_dir=tmp_path / "rl", num_workers=0, progress=False),
        env=replace(rl.env, envs_per_task=1, episode_steps=30),
        ppo=replace(rl.ppo, steps=80, chunk=5, rollout_chunks=8, minibatch_size=4),
        eval=replace(rl.eval, every=0, final_episodes=0),
    )
    assert rl.ppo.trainable == "residual" and rl.ppo.kl_coef > 0
    out = finetune(rl)
    before, after = load_tensors(init)[0], load_tensors(out["policy"])[0]
    backbone = [k for k in before if not k.startswith("normalizer")]
    assert backbone and all(torch.equal(before[k], after[f"policy.{k}"]) for k in backbone)
    last = max(int(k.split(".")[1]) for k in after if k.startswith("residual."))
    # the residual's output layer starts at zero: non-zero, it has learned something
    assert after[f"residual.{last}.weight"].abs().sum() > 0
    acc = EventAccumulator(str(tmp_path / "rl" / "tb"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert {"train/max_stage", "loss/kl_prior"} <= set(tags)
    kl = [e.value for e in acc.Scalars("loss/kl_prior")]
    assert all(math.isfinite(v) and v >= 0 for v in kl) and any(v > 0 for v in kl)
