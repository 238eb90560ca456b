"""Push-T suite and expert, the diffusion family, self-guidance, adaptive chunking, chunk
EMA, BID and the perturbation wrapper."""

import numpy as np
import pytest
import torch

from chunkrl.algos.bc import (
    BC_PRESETS,
    BCConfig,
    BCEvalConfig,
    BCOptimConfig,
    BCPolicyConfig,
    train_bc,
)
from chunkrl.algos.run_dir import RunConfig
from chunkrl.core import ConfigError
from chunkrl.data import make_chunk_windows, read_episodes
from chunkrl.data.collect import CollectConfig, collect_demos
from chunkrl.data.windows import stack_frames
from chunkrl.envs import make_env
from chunkrl.eval import evaluate
from chunkrl.eval.report import summarize_results
from chunkrl.policies import load_policy
from chunkrl.policies.diffusion import DiffusionPolicy, DiffusionPolicyConfig
from chunkrl.steering import AdaptiveChunking, BIDSource, ChunkEMA, Replan


def _dp(denoiser="unet", seed=0, **kw) -> DiffusionPolicy:
    """A tiny policy sampling with DDIM-10 unless `kw` says otherwise."""
    torch.manual_seed(seed)
    kw = {"sampler": "ddim", "sample_steps": 10, **kw}
    cfg = DiffusionPolicyConfig(
        obs_dim=3 * 4,
        raw_obs_dim=4,
        obs_frames=3,
        action_dim=2,
        chunk_size=8,
        denoiser=denoiser,
        unet_dims=(16, 32),
        mlp_hidden=(32, 32),
        time_dim=16,
        **kw,
    )
    return DiffusionPolicy(cfg).eval()


def test_the_family_defaults_to_the_measured_push_t_recipe():
    """`--policy.family diffusion` alone gives the denoiser and sampler `pusht-dp` measured
    (BENCHMARKS.md § Diffusion policy), not an unmeasured one."""
    measured, default = BC_PRESETS["pusht-dp"].policy.diffusion, BCPolicyConfig().diffusion
    for name in ("denoiser", "mlp_hidden", "sampler", "sample_steps", "eta", "obs_history"):
        assert getattr(default, name) == getattr(measured, name), name


@pytest.mark.parametrize("denoiser", ["unet", "mlp"])
def test_ddim_eta0_is_deterministic_given_the_start_noise(denoiser):
    policy, obs = _dp(denoiser), torch.randn(5, 12)
    noise = torch.randn(5, 8, 2)
    a = policy.sample(obs, noise)
    policy.reseed(123)  # the generator is not used with eta = 0
    b = policy.sample(obs, noise)
    assert torch.equal(a, b) and a.shape == (5, 8, 2)
    policy.set_sampling(sampler="ddpm", sample_steps=100)
    c = policy.sample(obs, noise)
    assert not torch.allclose(a, c)  # DDPM adds noise at every step


def test_self_guidance_weight_zero_is_vanilla_and_batched_pass_equals_two_passes():
    policy, obs = _dp(), torch.randn(4, 12)
    noise = torch.randn(4, 8, 2)
    vanilla = policy.sample(obs, noise)
    policy.set_sampling(sg_weight=0.5)
    policy.set_sampling(sg_weight=0.0)
    assert torch.equal(policy.sample(obs, noise), vanilla)
    x, cond, past, w = torch.randn(4, 8, 2), obs[:, 4:], obs[:, :8], 2.2
    before = policy.evaluations
    guided = policy.guided_eps(x, 50, cond, past, w)
    assert policy.evaluations - before == 8  # both conditions in one call of 2B rows
    steps = torch.full((4,), 50)
    two = (1 + w) * policy.ema_net(x, steps, cond) - w * policy.ema_net(x, steps, past)
    torch.testing.assert_close(guided, two, rtol=1e-5, atol=1e-5)
    policy.set_sampling(sg_weight=w)
    assert not torch.allclose(policy.sample(obs, noise), vanilla)


def test_the_past_condition_is_in_the_newest_slots_units():
    """Each slot of the stacked frames has its own statistics; with all frames equal the two
    conditions are equal, so self-guidance at any weight samples what vanilla does."""
    policy = _dp()
    n = policy.normalizer
    n.obs_mean.copy_(torch.tensor([0.0, 1, 2, 3, 0.5, 1.5, 2.5, 3.5, 1, 2, 3, 4]))
    n.obs_std.copy_(torch.tensor([1.0, 2, 3, 4, 1.5, 2.5, 3.5, 4.5, 2, 3, 4, 5]))
    frame = torch.randn(6, 4)
    obs_in = policy.encode_obs(frame.repeat(1, 3))
    cond, past = policy.conditions(obs_in)
    torch.testing.assert_close(past, cond)
    noise = torch.randn(6, 8, 2)
    vanilla = policy.sample(obs_in, noise)
    policy.set_sampling(sg_weight=2.0)
    torch.testing.assert_close(policy.sample(obs_in, noise), vanilla, rtol=1e-4, atol=1e-4)


def test_self_guidance_negates_the_oldest_frames_and_samples_from_the_ema_weights():
    policy = _dp()  # identity statistics: the conditions are the frames themselves
    obs = torch.randn(3, 12)  # frames t-2, t-1, t
    cond, past = policy.conditions(obs)
    assert torch.equal(cond, obs[:, 4:]) and torch.equal(past, obs[:, :8])
    seen = []
    guided = policy.guided_eps
    policy.guided_eps = lambda x, k, c, p, w: seen.append((c, p, w)) or guided(x, k, c, p, w)
    policy.set_sampling(sg_weight=0.5)
    policy.sample(obs, torch.randn(3, 8, 2))
    assert all(torch.equal(c, cond) and torch.equal(p, past) and w == 0.5 for c, p, w in seen)
    noise = torch.randn(3, 8, 2)
    before = policy.sample(obs, noise)
    with torch.no_grad():
        next(policy.net.parameters()).add_(1.0)  # the trained weights: not what samples
        assert torch.equal(policy.sample(obs, noise), before)
        next(policy.ema_net.parameters()).add_(1.0)
        assert not torch.allclose(policy.sample(obs, noise), before)


def test_the_ema_weights_follow_the_trained_ones_with_a_warmed_up_decay():
    policy = _dp(ema_decay=0.9)
    ema0 = [q.detach().clone() for q in policy.ema_net.parameters()]
    with torch.no_grad():
        for q in policy.net.parameters():
            q.add_(1.0)
    policy.ema_updates.fill_(1000)  # past the warm-up: decay = min(0.9, 1001 / 1010)
    policy.after_update()
    for e0, e, q in zip(ema0, policy.ema_net.parameters(), policy.net.parameters()):
        torch.testing.assert_close(e, e0 + 0.1 * (q - e0))
    ema1 = [q.detach().clone() for q in policy.ema_net.parameters()]
    policy.ema_updates.fill_(0)  # the first update: decay (1 + 0) / (10 + 0) = 0.1
    policy.after_update()
    for e1, e, q in zip(ema1, policy.ema_net.parameters(), policy.net.parameters()):
        torch.testing.assert_close(e, e1 + 0.9 * (q - e1))
    assert int(policy.ema_updates) == 1


def test_sampling_settings_are_checked():
    from chunkrl.policies import ActorCritic

    policy = _dp()
    with pytest.raises(ConfigError, match="samples its chunks by denoising"):
        ActorCritic(policy)
    with pytest.raises(ConfigError, match="sample_steps"):
        policy.set_sampling(sample_steps=0)
    with pytest.raises(ConfigError, match="unknown sampling"):
        policy.set_sampling(guidance=1.0)
    for name, bad in (("sg_weight", float("nan")), ("eta", float("inf")), ("eta", -1)):
        with pytest.raises(ConfigError, match=f"^policy.{name} must be >= 0, got {bad}$"):
            policy.set_sampling(**{name: bad})
    with pytest.raises(
        ConfigError, match="^policy.clip_sample must be a finite number > 0, got inf"
    ):
        DiffusionPolicyConfig(
            obs_dim=12, raw_obs_dim=4, obs_frames=3, action_dim=2, clip_sample=float("inf")
        ).validate()
    with pytest.raises(ConfigError, match="obs_features"):
        DiffusionPolicyConfig(
            obs_dim=12, raw_obs_dim=4, obs_frames=3, action_dim=2, obs_features="x"
        ).validate()
    with pytest.raises(ConfigError, match="obs_frames"):
        DiffusionPolicyConfig(obs_dim=8, raw_obs_dim=4, obs_frames=2, action_dim=2).validate()


def _ac(tau=0.97):
    return AdaptiveChunking(1, 3, 2, tau=tau, action_mean=np.zeros(2), action_std=np.ones(2))


def test_adaptive_chunking_keeps_an_agreeing_queue_and_replaces_a_disagreeing_one():
    ex = _ac()
    ex.reset([0])
    first = np.array([[[1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]])
    ex.update(np.array([0]), first)  # empty queue: taken
    plan, n = ex.plan()
    assert n[0] == 1 and np.allclose(plan[0, 0], [1, 0])
    ex.advance(np.array([1]))
    agree = np.array([[[2.0, 0.1], [9.0, 9.0], [9.0, 9.0]]])  # cos(queue[0], new[0]) ~ 1
    ex.update(np.array([0]), agree)
    assert np.allclose(ex.plan()[0][0, 0], [2, 0])  # kept the queue
    ex.advance(np.array([1]))
    turn = np.array([[[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]]])  # orthogonal: cos = 0 < tau
    ex.update(np.array([0]), turn)
    assert np.allclose(ex.plan()[0][0, 0], [0, 1]) and ex.remaining[0] == 3
    for _ in range(3):  # the queue runs out: the next chunk is taken whatever it says
        ex.advance(np.array([1]))
    assert ex.remaining[0] == 0
    ex.update(np.array([0]), first)
    assert np.allclose(ex.plan()[0][0, 0], [1, 0]) and ex.remaining[0] == 3


def test_adaptive_chunking_compares_normalised_actions():
    ex = AdaptiveChunking(1, 2, 2, tau=0.97, action_mean=np.array([100.0, 100.0]))
    ex.reset([0])
    ex.update(np.array([0]), np.array([[[101.0, 100.0], [0, 0]]]))
    ex.advance(np.array([1]))  # one action left; raw cosine of (101,100) vs (100,101) ~ 1
    ex.update(np.array([0]), np.array([[[100.0, 101.0], [0, 0]]]))
    assert np.allclose(ex.plan()[0][0, 0], [100, 101])  # normalised they are orthogonal


def test_chunk_ema_mixes_the_overlap_and_replan_replaces():
    ema = ChunkEMA(1, 3, 1, lam=0.5)
    ema.reset([0])
    ema.update(np.array([0]), np.array([[[0.0], [2.0], [4.0]]]))
    ema.advance(np.array([1]))  # queue: 2, 4 (and a stale slot)
    ema.update(np.array([0]), np.array([[[10.0], [10.0], [10.0]]]))
    assert np.allclose(ema.queue[0, :, 0], [6.0, 7.0, 10.0])
    rp = Replan(1, 3, 1)
    rp.reset([0])
    rp.update(np.array([0]), np.array([[[0.0], [2.0], [4.0]]]))
    rp.advance(np.array([1]))
    rp.update(np.array([0]), np.array([[[10.0], [11.0], [12.0]]]))
    assert np.allclose(rp.queue[0, :, 0], [10, 11, 12]) and rp.planned([0])[1][0] == 3


class _FixedSampler:
    """A stand-in policy whose `predict` returns prepared chunks in order."""

    def __init__(self, chunks, config):
        self.chunks, self.config = chunks, config
        self.normalizer = _dp().normalizer  # identity statistics

    def predict(self, obs):
        return self.chunks[: len(obs)]


def test_bid_keeps_the_chunks_coherent_with_the_plan_then_contrasts_with_the_weak_policy():
    cfg = _dp().config
    obs = np.zeros((1, 12), np.float32)
    # two modes of the strong policy (+1, -1) and a weak policy spread over both: the
    # previous plan decides the mode, forward contrast the sample within it
    levels = [1.0, 1.05, -1.0, -1.05]
    strong = np.stack([np.full((8, 2), v) for v in levels]).astype(np.float32)
    weak = np.stack([np.full((8, 2), v) for v in (3.0, 3.0, -3.0, -3.0)]).astype(np.float32)
    bid = BIDSource(_FixedSampler(strong, cfg), _FixedSampler(weak, cfg), samples=4, modes=2)
    for sign in (1.0, -1.0):
        plan = Replan(1, 8, 2)
        plan.reset([0])
        plan.update(np.array([0]), np.full((1, 8, 2), sign * 0.9, np.float32))
        chosen = bid(obs, np.array([0]), plan)[0]
        assert np.sign(chosen).min() == np.sign(chosen).max() == sign
    # forward contrast alone: the sample in the weak policy's mode loses
    strong = np.stack([np.ones((8, 2)), np.full((8, 2), 1.1), np.full((8, 2), -3.0)])
    weak = np.full((3, 8, 2), -3.0)
    cost = BIDSource.forward_contrast(torch.tensor(strong)[None], torch.tensor(weak)[None])
    assert cost.argmax().item() == 2


def _bid_by_hand(strong, weak, plan, valid, rho=0.5, modes=3) -> np.ndarray:
    """The reference's bidirectional_sampler for one env, written out with loops."""

    def dist(a, b):  # the mean over steps of the per-step distance
        return np.linalg.norm(a - b, axis=-1).mean()

    n = len(strong)
    cost = np.zeros(n)
    if valid:
        w = np.array([rho**t if t < valid else 0.0 for t in range(strong.shape[1])])
        w /= w.sum()
        cost = np.array([(w * np.linalg.norm(c - plan, axis=-1)).sum() for c in strong])
        wcost = [(w * np.linalg.norm(c - plan, axis=-1)).sum() for c in weak]
        keep, wkeep = np.argsort(cost)[: n // modes], np.argsort(wcost)[: n // modes]
        strong, weak, cost = strong[keep], weak[wkeep], cost[keep]
    k = len(strong) // 2
    score = []
    for i, c in enumerate(strong):
        pos = sorted(dist(c, o) for j, o in enumerate(strong) if j != i)[:k]
        neg = sorted(dist(c, o) for o in weak)[:k]
        score.append(cost[i] + np.mean(pos) - np.mean(neg))
    return strong[int(np.argmin(score))]


def test_bid_picks_the_reference_samplers_chunk_with_and_without_a_plan():
    """15 samples, 3 modes, decay 0.5 (the reference's Push-T settings): the pick minimises
    backward cost + forward contrast over the 5 most coherent samples where a plan exists,
    and forward contrast over all 15 at an episode's first step."""
    cfg = _dp().config
    rng = np.random.default_rng(0)
    strong = rng.standard_normal((3 * 15, 8, 2)).astype(np.float32)
    weak = rng.standard_normal((3 * 15, 8, 2)).astype(np.float32)
    bid = BIDSource(_FixedSampler(strong, cfg), _FixedSampler(weak, cfg), samples=15)
    plans = rng.standard_normal((2, 8, 2)).astype(np.float32)
    executor = Replan(3, 8, 2)
    executor.reset([0, 1, 2])
    executor.update(np.array([0, 2]), plans)  # env 1 has just started: no plan
    executor.advance(np.array([1, 0, 1]))  # 7 planned steps left for envs 0 and 2
    chosen = bid(np.zeros((3, 12), np.float32), np.arange(3), executor)
    plan, valid = executor.planned(np.arange(3))
    for e in range(3):
        rows = slice(15 * e, 15 * (e + 1))
        want = _bid_by_hand(strong[rows], weak[rows], plan[e], int(valid[e]))
        np.testing.assert_allclose(chosen[e], want, rtol=0, atol=1e-6)
    spike, offset = np.zeros((1, 1, 8, 2)), np.zeros((1, 1, 8, 2))
    spike[..., 3, 0], offset[..., 0] = 5.0, 1.1
    contrast = BIDSource.forward_contrast  # a spike of 5 on one step of 8 is nearer than 1.1 on all
    assert (
        contrast(torch.tensor(np.concatenate([spike, offset], 1)), torch.zeros(1, 2, 8, 2)).argmax()
        == 0
    )
    with pytest.raises(ConfigError, match="modes must be in"):
        BIDSource(_FixedSampler(strong, cfg), _FixedSampler(weak, cfg), samples=15, modes=8)


def test_pusht_perturbation_moves_the_block_by_p_pixels_a_step():
    start = {"state": [50.0, 50.0, 300.0, 300.0, 0.5]}  # the agent far from the block
    far = np.array([50.0, 50.0])
    for p in (0.0, 2.0):
        env = make_env("pusht/pusht", perturb=p)
        obs, _ = env.reset(options=start)
        block = [obs[2:4].copy()]
        for _ in range(5):
            obs, *_ = env.step(far)
            block.append(obs[2:4].copy())
        steps = np.diff(np.array(block), axis=0)
        assert np.allclose(steps, p, atol=1e-3), steps


def test_obs_history_wrapper_matches_training_windows():
    env = make_env("pusht/pusht", obs_frames=3)
    raw = make_env("pusht/pusht")
    obs, _ = env.reset(seed=4)
    r, _ = raw.reset(seed=4)
    seen, stacked = [r], [obs]
    for a in ([100.0, 100.0], [120.0, 90.0], [140.0, 80.0]):
        obs, *_ = env.step(np.array(a))
        r, *_ = raw.step(np.array(a))
        seen.append(r)
        stacked.append(obs)
    assert env.observation_space.shape == (66,)
    np.testing.assert_allclose(np.stack(stacked), stack_frames(np.stack(seen), 3))


@pytest.fixture(scope="module")
def pusht_demos(tmp_path_factory):
    out = tmp_path_factory.mktemp("pusht") / "pusht.h5"
    summary = collect_demos(
        CollectConfig(env="pusht/pusht", out=out, episodes_per_task=3, num_workers=2)
    )
    return out, summary


def test_expert_reaches_the_goal_on_seeded_episodes(pusht_demos):
    out, summary = pusht_demos
    episodes, meta = read_episodes(out)
    assert len(episodes) == 3 and summary["expert_success"] >= 0.75
    assert all(e.success and e.length <= 300 and e.obs.shape[1] == 22 for e in episodes)
    assert meta["expert"]["pusht"]["attempts"] <= 4


def test_tiny_diffusion_bc_loss_falls_and_evaluates_with_every_steering(
    pusht_demos, tmp_path, tiny_unet
):
    out, _ = pusht_demos
    cfg = BCConfig(
        dataset=out,
        run=RunConfig(run_dir=tmp_path / "dp", seed=0, num_workers=0),
        policy=BCPolicyConfig(family="diffusion", chunk_size=8, diffusion=tiny_unet),
        optim=BCOptimConfig(steps=150, batch_size=64, lr=1e-3),
        eval=BCEvalConfig(episodes=0),
        log_every=50,
    )
    res = train_bc(cfg)
    policy = load_policy(res["policy"]).eval()
    assert isinstance(policy, DiffusionPolicy) and policy.config.obs_frames == 3
    assert policy.config.denoiser == "unet"
    assert (tmp_path / "dp" / "loss_curve.png").exists()
    windows = make_chunk_windows(read_episodes(out)[0], 8, frames=3)
    batch = dict(zip(("obs", "actions", "mask"), windows.sample(512, torch.Generator())))
    torch.manual_seed(0)
    fresh = DiffusionPolicy(policy.config)
    fresh.normalizer.load_state_dict(policy.normalizer.state_dict())
    torch.manual_seed(1)
    trained_loss = policy.loss(batch).item()
    torch.manual_seed(1)
    assert trained_loss < 0.5 * fresh.loss(batch).item()
    policy.set_sampling(sg_weight=1.0)
    for executor in ("closed_loop", "adaptive", "ema"):
        r = evaluate(
            policy,
            "pusht/pusht",
            1,
            executor=executor,
            num_workers=0,
            max_episode_steps=6,
            progress=False,
            perturb=1.0,
        )
        assert r[0].length == 6 and r[0].queries == 6
        assert r[0].evaluations == 6 * 10 * 2  # steps x DDIM steps x (cond, past)
    summary = summarize_results(r)["mean"]
    assert 0.0 <= summary["score"] <= 1.0 and summary["evaluations_per_step"] == 20


def test_steering_methods_combine_and_refuse_conflicts():
    from chunkrl.policies import MLPChunkPolicy, MLPPolicyConfig
    from chunkrl.steering.methods import SteeringConfig, SteeringPlan, apply_sampling, plan_steering

    plan = plan_steering(SteeringConfig(steer="sg+ac", sg_weight=1.5, ac_tau=0.9))
    assert plan.executor == "adaptive" and plan.executor_kwargs == {"tau": 0.9}
    assert plan.sampling == {"sg_weight": 1.5} and not plan.bid
    assert plan_steering(SteeringConfig(steer="bid")).executor == "replan"
    with pytest.raises(ConfigError, match="both choose"):
        plan_steering(SteeringConfig(steer="ac+ema"))
    with pytest.raises(ConfigError, match="unknown method 'cfg'"):
        plan_steering(SteeringConfig(steer="sg+cfg"))
    mlp = MLPChunkPolicy(MLPPolicyConfig(obs_dim=4, action_dim=2))
    with pytest.raises(ConfigError, match="^steer sg: a mlp policy .* needs a diffusion policy"):
        apply_sampling(mlp, plan)
    with pytest.raises(ConfigError, match="^--sampler / --sample-steps: a mlp policy"):
        apply_sampling(
            mlp, SteeringPlan(None, sampling={"sampler": "ddpm"}), "--sampler / --sample-steps"
        )


@pytest.mark.parametrize(
    ("change", "says"),
    [
        ({"denoiser": "unet", "kernel": 4}, "policy.kernel must be odd and >= 1, got 4"),
        (
            {"denoiser": "unet", "unet_dims": ()},
            r"policy.unet_dims must be one or more positive widths, got \(\)",
        ),
        ({"denoiser": "mlp", "mlp_hidden": (32, 0)}, "policy.mlp_hidden must be one or more"),
        ({"time_dim": 2}, "policy.time_dim must be even and >= 4, got 2"),
        ({"train_steps": 0}, "policy.train_steps must be >= 1, got 0"),
        (
            {"denoiser": "unet", "chunk_size": 6, "unet_dims": (8, 16, 32)},
            "chunk_size 6 must divide by 2",
        ),
    ],
)
def test_a_denoiser_that_cannot_be_built_is_refused_by_validate(change, says):
    """Checked with the rest of the config, before any run folder exists (an even kernel
    used to fail at the first update, time_dim 2 to give NaN)."""
    cfg = DiffusionPolicyConfig(obs_dim=12, raw_obs_dim=4, obs_frames=3, action_dim=2, chunk_size=8)
    for k, v in change.items():
        setattr(cfg, k, v)
    with pytest.raises(ConfigError, match=says):
        cfg.validate()


def test_cli_eval_steers_a_diffusion_checkpoint(pusht_demos, tmp_path):
    from chunkrl.cli import main

    out, _ = pusht_demos
    run = tmp_path / "dp"
    args = [
        "train",
        "--dataset",
        str(out),
        "--run.run-dir",
        str(run),
        "--run.num-workers",
        "0",
        "--policy.family",
        "diffusion",
        "--policy.chunk-size",
        "8",
        "--optim.steps",
        "20",
        "--optim.batch-size",
        "16",
        "--eval.episodes",
        "0",
        "--run.keep-checkpoints",
        "--run.checkpoint-every",
        "10",
        "--policy.diffusion.denoiser",
        "mlp",
        "--policy.diffusion.mlp-hidden",
        "32",
        "32",
        "--policy.diffusion.sample-steps",
        "10",
    ]
    assert main(args) == 0
    weak = run / "checkpoints" / "policy_0000010.safetensors"
    assert weak.exists()
    for steer in ("sg+ac", "bid"):
        ev = [
            "eval",
            "--checkpoint",
            str(run / "policy.safetensors"),
            "--episodes",
            "1",
            "--steer",
            steer,
            *(
                ["--bid-weak", str(weak), "--bid-samples", "3", "--bid-modes", "1"]
                if steer == "bid"
                else []
            ),
            "--perturb",
            "1",
            "--max-episode-steps",
            "4",
            "--num-workers",
            "0",
            "--out",
            str(tmp_path / steer),
            "--no-progress",
        ]
        assert main(ev) == 0
        import json

        res = json.loads((tmp_path / steer / "results.json").read_text())
        per_step = res["summary"]["mean"]["evaluations_per_step"]
        assert per_step == (20 if steer == "sg+ac" else 2 * 3 * 10)
        assert res["meta"]["steer"] == steer and res["meta"]["perturb"] == 1.0
    # a policy trained with a guidance weight samples with it: an sg evaluation, named so
    guided = tmp_path / "dp_sg"
    assert main([*args[:4], str(guided), *args[5:], "--policy.diffusion.sg-weight", "0.5"]) == 0
    ev = ["eval", "--checkpoint", str(guided / "policy.safetensors"), "--episodes", "1"]
    assert main([*ev, "--max-episode-steps", "4", "--num-workers", "0", "--no-progress"]) == 0
    res = json.loads((guided / "eval_sg_open_loop_w0.5" / "results.json").read_text())
    assert res["meta"]["steer"] == "sg" and res["meta"]["sampling"]["sg_weight"] == 0.5
    assert res["summary"]["mean"]["evaluations_per_step"] == 2 * 10 / 4  # 2 passes, 4 steps


def _tiny_diffusion_run(dataset, run_dir, chunk=4):
    cfg = BCConfig(
        dataset=dataset,
        run=RunConfig(run_dir=run_dir, seed=0, num_workers=0),
        policy=BCPolicyConfig(family="diffusion", chunk_size=chunk),
        optim=BCOptimConfig(steps=20, batch_size=16),
        eval=BCEvalConfig(episodes=0),
        log_every=10,
    )
    cfg.policy.diffusion.denoiser, cfg.policy.diffusion.mlp_hidden = "mlp", (32, 32)
    return load_policy(train_bc(cfg)["policy"]).eval()


def test_diffusion_trains_and_evaluates_on_metaworld(mt10_demos, tmp_path):
    policy = _tiny_diffusion_run(mt10_demos, tmp_path / "mw")
    assert policy.config.obs_dim == 3 * policy.config.raw_obs_dim
    policy.set_sampling(sg_weight=1.0)
    res = evaluate(
        policy,
        "metaworld/mt10",
        1,
        tasks=["push-v3"],
        executor="adaptive",
        num_workers=0,
        max_episode_steps=5,
        progress=False,
        perturb=1.0,
    )
    assert res[0].length == 5 and res[0].queries == 5


def test_bid_reads_both_policies_samples_in_the_policys_units_and_reseeds_both():
    """A weak checkpoint of other demos normalises actions differently: its samples are
    compared in the policy's units. `evaluate` reseeds the policy with its seed base and the
    weak one from its start, so an evaluation repeats."""
    policy, weak = _dp(seed=0), _dp(seed=1)
    weak.normalizer.act_mean.fill_(3.0)
    weak.normalizer.act_std.fill_(0.5)
    source = BIDSource(policy, weak, samples=3, modes=1)
    obs = np.random.default_rng(0).standard_normal((2, 12)).astype(np.float32)
    weak.reseed(0)
    want = policy.normalizer.normalize_actions(torch.as_tensor(weak.predict(np.repeat(obs, 3, 0))))
    weak.reseed(0)
    torch.testing.assert_close(source._samples(weak, obs), want.view(2, 3, 8, 2))
    source.reseed(7)
    for p, seed in ((policy, 7), (weak, 0)):
        assert torch.equal(p.generator.get_state(), torch.Generator().manual_seed(seed).get_state())
