import json
import os
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from chunkrl.core import CheckpointError, ConfigError, EnvError, WriteBehind
from chunkrl.core.io import load_tensors, read_tensor_meta, save_tensors
from chunkrl.data import Episode, make_chunk_windows
from chunkrl.policies import (
    FAMILIES,
    ActorCritic,
    ChunkPolicy,
    GaussianChunkHead,
    MLPChunkPolicy,
    MLPPolicyConfig,
    PolicyConfig,
    ValueHead,
    load_actor_critic,
    load_policy,
    register_family,
    save_policy,
)

# MetaWorld's `metaworld_relative` feature spec (what training copies from the suite)
RELATIVE = {
    "positions": {"hand": [0, 3], "object": [4, 7], "object2": [11, 14], "goal": [36, 39]},
    "pairs": [["object", "hand"], ["object2", "hand"], ["goal", "object"], ["goal", "hand"]],
    "scale": 0.1,
}


def _policy(**kw):
    torch.manual_seed(0)
    return MLPChunkPolicy(
        MLPPolicyConfig(obs_dim=5, action_dim=2, chunk_size=3, hidden=(16, 16), **kw)
    )


def _multitask_policy(**kw):
    """obs_dim 8: 5 state dims, then a one-hot over 3 tasks."""
    torch.manual_seed(0)
    cfg = MLPPolicyConfig(
        obs_dim=8, action_dim=2, chunk_size=3, hidden=(16, 16), tasks=("a", "b", "c"), **kw
    )
    return MLPChunkPolicy(cfg)


def _multitask_obs():
    obs = torch.randn(6, 8)
    obs[:, 5:] = torch.eye(3)[[0, 1, 2, 0, 1, 2]]
    return obs


def test_predict_shape_and_obs_check():
    p = _policy()
    assert p.predict(np.zeros((7, 5))).shape == (7, 3, 2)
    assert p.predict(np.zeros(5)).shape == (1, 3, 2)
    with pytest.raises(EnvError, match=r"expects \(B, 5\)"):
        p.predict(np.zeros((7, 6)))
    with pytest.raises(ConfigError, match="wrap it in ActorCritic"):
        p.predict(np.zeros((7, 5)), deterministic=False)


def test_invalid_config():
    with pytest.raises(ConfigError, match="policy.chunk_size"):
        MLPChunkPolicy(MLPPolicyConfig(obs_dim=5, action_dim=2, chunk_size=0))
    with pytest.raises(ConfigError, match="policy.loss must be 'mse' or 'l1', got 'nll'"):
        _policy(loss="nll")


@pytest.mark.parametrize("kind", ["mse", "l1"])
def test_mlp_loss_is_the_masked_error_in_normalised_units(kind):
    """Bit for bit the BC loss chunkrl always used: the error summed over unpadded steps and
    action dims, over their count."""
    p = _policy(loss=kind)
    with torch.no_grad():
        p.normalizer.act_mean.fill_(0.2)
        p.normalizer.act_std.fill_(0.5)
    obs, actions = torch.randn(4, 5), torch.randn(4, 3, 2)
    mask = torch.tensor([[1, 1, 1], [1, 1, 0], [1, 0, 0], [1, 1, 1]], dtype=torch.bool)
    target = (actions - 0.2) / 0.5
    diff = p.mean(obs) - target
    err = diff.abs() if kind == "l1" else diff**2
    m = mask.unsqueeze(-1).float()
    expected = (err * m).sum() / (m.sum() * 2)
    got = p.loss({"obs": obs, "actions": actions, "mask": mask})
    assert torch.equal(got, expected)


def test_chunk_log_prob_is_sum_over_all_dims():
    head = GaussianChunkHead(3, 2, init_log_std=0.0)
    mean = torch.zeros(1, 3, 2)
    dist = head.distribution(mean)
    x = torch.ones(1, 3, 2)
    expected = 6 * (-0.5 * 1.0 - 0.5 * np.log(2 * np.pi))
    assert head.log_prob(dist, x).item() == pytest.approx(expected, rel=1e-6)
    mask = torch.tensor([[True, True, False]])
    assert head.log_prob(dist, x, mask).item() == pytest.approx(expected * 4 / 6, rel=1e-6)


def test_the_log_std_stays_inside_its_clamp_and_can_come_back():
    from chunkrl.algos.training_state import clipped_step

    head = GaussianChunkHead(2, 1, init_log_std=-4.9)
    opt = torch.optim.AdamW(head.parameters(), lr=0.05)
    x = torch.zeros(64, 2, 1)
    for _ in range(20):  # a wide std is unlikely for samples at the mean: it shrinks
        loss = -head.log_prob(head.distribution(torch.zeros(64, 2, 1)), x).mean()
        assert clipped_step(head, opt, loss, 1.0) is None
    # momentum would carry the parameter past -5, where the clamp passes no gradient
    assert head.log_std.min().item() == -5.0
    far = torch.full((64, 2, 1), 3.0)
    for _ in range(20):  # samples far from the mean ask for a wider std: it comes back
        loss = -head.log_prob(head.distribution(torch.zeros(64, 2, 1)), far).mean()
        assert clipped_step(head, opt, loss, 1.0) is None
    assert head.log_std.min().item() > -4.8


def test_plain_policy_round_trip(tmp_path):
    """A policy alone saves no RL heads and loads back as itself."""
    p = _policy()
    p.normalizer.obs_mean.fill_(0.3)
    path = tmp_path / "ckpt" / "policy.safetensors"
    save_policy(p, path, extra={"step": 7})
    meta = json.loads(path.with_suffix(".json").read_text())
    assert meta["format"] == "chunkrl.policy.v2" and meta["actor_critic"] is None
    assert meta["extra"] == {"step": 7}
    tensors, _ = load_tensors(path)
    assert not any(k.startswith(("gaussian", "value_head")) for k in tensors)
    q = load_policy(path)
    assert type(q) is MLPChunkPolicy and not q.training
    obs = np.random.default_rng(0).normal(size=(4, 5))
    np.testing.assert_array_equal(p.predict(obs), q.predict(obs))
    assert q.config == p.config
    assert not any(f.name.endswith(".tmp") for f in path.parent.iterdir())


def test_actor_critic_round_trip(tmp_path):
    """An ActorCritic saves its heads and settings; `load_policy` gives it back whole, and
    `load_actor_critic` gives it back or wraps a plain policy in fresh heads."""
    ac = ActorCritic(
        _multitask_policy(), init_log_std=-0.5, value_hidden=(8,), value_task_heads=True
    )
    with torch.no_grad():
        ac.gaussian.log_std.fill_(-0.7)
    path = tmp_path / "ac.safetensors"
    save_policy(ac, path)
    back = load_policy(path)
    assert isinstance(back, ActorCritic) and back.settings() == ac.settings()
    obs = _multitask_obs()
    chunk = torch.randn(6, 2, 2)
    np.testing.assert_array_equal(back.predict(obs), ac.predict(obs))
    assert torch.equal(back.value(obs), ac.value(obs))
    assert torch.equal(back.log_prob(obs, chunk), ac.log_prob(obs, chunk))
    frozen = load_actor_critic(path, trainable="heads", value_task_heads=True)
    assert frozen.settings() == {**ac.settings(), "trainable": "heads"}
    torch.testing.assert_close(frozen.gaussian.log_std, ac.gaussian.log_std, rtol=0, atol=0)
    with pytest.raises(
        CheckpointError, match=r"ac.safetensors already has RL heads with value_hidden=\[8\]"
    ):
        load_actor_critic(path, value_hidden=(16,))

    plain = tmp_path / "plain.safetensors"
    save_policy(ac.policy, plain)
    fresh = load_actor_critic(plain, init_log_std=-2.0, value_hidden=(4,))
    assert fresh.settings()["value_hidden"] == (4,) and not fresh.training
    assert torch.equal(fresh.gaussian.log_std, torch.full((3, 2), -2.0))
    np.testing.assert_array_equal(fresh.predict(obs), ac.predict(obs))


def test_actor_critic_is_the_old_heads_around_any_policy():
    """Parameter order is log-std, value head, policy; building it draws from the RNG only for
    the value head; distribution/value are the Gaussian/value heads on the policy's mean and
    encoded obs."""
    p = _multitask_policy()
    torch.manual_seed(1)
    ac = ActorCritic(p, value_hidden=(8, 8), value_task_heads=True)
    after_ac = torch.rand(3)
    torch.manual_seed(1)
    vh = ValueHead(p.input_dim, (8, 8), 3)
    assert torch.equal(torch.rand(3), after_ac)
    for k, v in vh.state_dict().items():
        assert torch.equal(ac.value_head.state_dict()[k], v)
    names = [n for n, _ in ac.named_parameters()]
    assert names[0] == "gaussian.log_std"
    n_value = len(list(vh.parameters()))
    assert all(n.startswith("value_head.") for n in names[1 : 1 + n_value])
    assert all(n.startswith("policy.") for n in names[1 + n_value :])
    assert ac.actor_parameters() == [ac.gaussian.log_std, *p.parameters()]
    assert ac.critic_parameters() == list(ac.value_head.parameters())

    obs = _multitask_obs()
    dist = ac.distribution(obs, 2)
    assert torch.equal(dist.loc, p.mean(obs)[:, :2])
    assert torch.equal(dist.scale, torch.full((6, 2, 2), np.exp(-1.0), dtype=torch.float32))
    assert torch.equal(ac.value(obs), vh(p.encode_obs(obs), obs[:, 5:]))
    assert ac.config is p.config and ac.chunk_size == 3 and ac.normalizer is p.normalizer
    batch = {
        "obs": obs,
        "actions": torch.randn(6, 3, 2),
        "mask": torch.ones(6, 3, dtype=torch.bool),
    }
    assert torch.equal(ac.loss(batch), p.loss(batch))
    torch.manual_seed(0)
    sampled = ac.predict(obs, deterministic=False)
    assert sampled.shape == (6, 3, 2) and not np.allclose(sampled, ac.predict(obs))


def test_trainable_heads_leaves_the_policy_untouched():
    p = _multitask_policy()
    before = {k: v.clone() for k, v in p.state_dict().items()}
    ac = ActorCritic(p, value_hidden=(8,), trainable="heads")
    assert ac.actor_parameters() == [ac.gaussian.log_std]
    ac.train()
    assert ac.training and ac.value_head.training and not p.training
    opt = torch.optim.AdamW(ac.parameters(), lr=0.1, weight_decay=0.1)
    obs = _multitask_obs()
    loss = -ac.log_prob(obs, torch.randn(6, 3, 2)).mean() + (ac.value(obs) - 1).pow(2).mean()
    loss.backward()
    opt.step()
    for k, v in p.state_dict().items():
        assert torch.equal(v, before[k]), k
    assert not torch.equal(ac.gaussian.log_std, torch.full((3, 2), -1.0))
    with pytest.raises(ConfigError, match="trainable must be one of all, heads, .*; got 'head'"):
        ActorCritic(p, trainable="head")


def test_corrupt_missing_and_old_checkpoints(tmp_path):
    with pytest.raises(CheckpointError, match="does not exist"):
        load_policy(tmp_path / "nope.safetensors")
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(CheckpointError, match="corrupt"):
        load_policy(bad)
    good = tmp_path / "good.safetensors"
    save_policy(_policy(), good)
    data = good.read_bytes()
    trunc = tmp_path / "trunc.safetensors"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="corrupt"):
        load_policy(trunc)
    old = tmp_path / "old.safetensors"
    save_tensors(old, {"x": torch.zeros(1)}, {"format": "chunkrl.policy.v1", "family": "mlp"})
    with pytest.raises(
        CheckpointError, match=r"old.safetensors was written by an older chunkrl.*retrain"
    ):
        load_actor_critic(old)
    tensors, meta = load_tensors(good)
    alien = tmp_path / "alien.safetensors"
    save_tensors(alien, tensors, {**meta, "family": "transformer"})
    with pytest.raises(
        CheckpointError, match="alien.safetensors: unknown policy family 'transformer'"
    ):
        load_policy(alien)
    name = next(k for k, v in tensors.items() if v.is_floating_point())
    flipped = tmp_path / "flipped.safetensors"  # a byte of tensor data, the file still parses
    data = bytearray(good.read_bytes())
    data[-3] ^= 0xFF
    flipped.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="flipped.safetensors is corrupt: its tensors do not"):
        load_policy(flipped)
    odd = tmp_path / "odd.safetensors"
    for settings in ([1], {"init_log_std": "x"}):  # not an object; a number that is text
        save_tensors(odd, tensors, {**meta, "actor_critic": settings})
        with pytest.raises(CheckpointError, match="odd.safetensors: bad actor_critic settings"):
            load_policy(odd)
    misfit = tmp_path / "misfit.safetensors"
    save_tensors(misfit, {**tensors, name: torch.zeros(1, 1, 1)}, meta)
    with pytest.raises(CheckpointError, match=f"misfit.safetensors does not match.*{name}"):
        load_policy(misfit)
    for name_std, value in (("normalizer.act_std", 0.0), ("normalizer.obs_std", -1.0)):
        flat = tmp_path / "flat.safetensors"  # a std of 0 or below loaded as a policy
        save_tensors(flat, {**tensors, name_std: tensors[name_std] * 0 + value}, meta)
        with pytest.raises(CheckpointError, match=f"flat.safetensors: {name_std} has values <= 0"):
            load_policy(flat)
    diverged = tmp_path / "nan.safetensors"
    save_tensors(diverged, {**tensors, name: tensors[name] * float("nan")}, meta)
    with pytest.raises(CheckpointError, match=f"nan.safetensors has non-finite values in {name}$"):
        load_actor_critic(diverged)


def test_a_training_state_with_non_finite_weights_is_refused(tmp_path):
    from chunkrl.algos.training_state import load_training_state, save_training_state

    net = torch.nn.Linear(2, 2)
    opt = torch.optim.AdamW(net.parameters())
    path = tmp_path / "state.safetensors"
    save_training_state(path, {"net": net}, {"opt": opt}, {}, {"step": 3})
    assert load_training_state(path, {"net": net}, {"opt": opt}, {})[0]["step"] == 3
    with torch.no_grad():
        net.bias[0] = float("inf")
    save_training_state(path, {"net": net}, {"opt": opt}, {}, {"step": 4})
    with pytest.raises(
        CheckpointError, match="state.safetensors has non-finite values in module.net.bias"
    ):
        load_training_state(path, {"net": net}, {"opt": opt}, {})


def test_a_training_state_whose_optimiser_moments_do_not_fit_is_refused_in_one_line(tmp_path):
    from chunkrl.algos.training_state import load_training_state, save_training_state

    net = torch.nn.Linear(3, 2)
    opt = torch.optim.AdamW(net.parameters())
    net(torch.ones(1, 3)).sum().backward()
    opt.step()
    path = tmp_path / "state.safetensors"
    save_training_state(path, {"net": net}, {"opt": opt}, {}, {"step": 1})
    tensors, meta = load_tensors(path)
    tensors["optim.opt.0.exp_avg"] = torch.zeros(2, 2)  # the weight is (2, 3)
    save_tensors(path, tensors, meta)
    with pytest.raises(CheckpointError, match=r"optim.opt.0.exp_avg has shape \(2, 2\)"):
        load_training_state(path, {"net": net}, {"opt": opt}, {})


def test_checkpoints_written_in_the_background_are_the_tensors_at_hand_over(tmp_path):
    """`WriteBehind` (every trainer's checkpoints): the file holds the weights as they were
    when handed over, later writes to a path win, `flush` waits, and a failed write is raised
    by the next flush."""
    writer, policy = WriteBehind(), _policy()
    path = tmp_path / "ckpt" / "last.safetensors"
    save_policy(policy, path, writer=writer)
    first = {k: v.clone() for k, v in policy.state_dict().items()}
    with torch.no_grad():
        for p in policy.parameters():
            p.add_(1.0)  # training goes on while the file is written
    writer.flush()
    for k, v in load_policy(path).state_dict().items():
        assert torch.equal(v, first[k]), k
    save_policy(policy, path, writer=writer)
    writer.flush()
    assert torch.equal(
        load_policy(path).state_dict()["net.0.weight"], policy.state_dict()["net.0.weight"]
    )
    (tmp_path / "file").write_text("")
    save_tensors(tmp_path / "file" / "x.safetensors", {"x": torch.zeros(1)}, {}, writer)
    with pytest.raises(CheckpointError, match=r"writing .*file/x.safetensors failed"):
        writer.flush()
    writer.flush()  # raised once; the writer goes on


def test_metaworld_relative_features(tmp_path):
    """The features are the hand/object/goal differences in 10 cm units, appended after the
    normalised observation, and survive a checkpoint round trip."""
    torch.manual_seed(0)
    cfg = MLPPolicyConfig(
        obs_dim=49,
        action_dim=4,
        hidden=(16,),
        obs_features="metaworld_relative",
        obs_feature_spec=RELATIVE,
    )
    p = MLPChunkPolicy(cfg)
    assert p.input_dim == 49 + 12
    obs = torch.zeros(2, 49)
    obs[:, 0:3] = torch.tensor([0.1, 0.6, 0.2])  # hand
    obs[:, 4:7] = torch.tensor([0.0, 0.7, 0.02])  # object
    obs[:, 36:39] = torch.tensor([-0.1, 0.8, 0.3])  # goal
    enc = p.encode_obs(obs)
    assert enc.shape == (2, 61)
    torch.testing.assert_close(enc[:, :49], p.normalizer.normalize_obs(obs))
    feats = enc[0, 49:].view(4, 3)
    torch.testing.assert_close(feats[0], torch.tensor([-1.0, 1.0, -1.8]))  # object - hand
    torch.testing.assert_close(feats[1], torch.tensor([-1.0, -6.0, -2.0]))  # object2 (0) - hand
    torch.testing.assert_close(feats[2], torch.tensor([-1.0, 1.0, 2.8]))  # goal - object
    torch.testing.assert_close(feats[3], torch.tensor([-2.0, 2.0, 1.0]))  # goal - hand
    path = tmp_path / "policy.safetensors"
    save_policy(p, path)
    q = load_policy(path)
    assert q.config.obs_features == "metaworld_relative" and q.config.obs_feature_spec == RELATIVE
    np.testing.assert_array_equal(p.predict(obs), q.predict(obs))


def test_obs_features_errors():
    with pytest.raises(ConfigError, match="policy.obs_features: unknown feature set 'xyz'"):
        _policy(obs_features="xyz")
    with pytest.raises(ConfigError, match="reads observation dims up to 39"):
        _policy(obs_features="metaworld_relative", obs_feature_spec=RELATIVE)  # obs_dim 5


def test_task_heads_pick_the_output_layer_by_the_one_hot(tmp_path):
    """With task heads, a task's actions and value depend only on its own output layer: moving
    another task's head changes nothing for it; the checkpoint keeps the heads."""
    p = _multitask_policy(task_heads=True)
    ac = ActorCritic(p, value_hidden=(8,), value_task_heads=True)
    obs = _multitask_obs()
    before_mean, before_v = p.mean(obs), ac.value(obs)
    # the same input under two tasks gives two different chunks
    other = obs.clone()
    other[:, 5:] = torch.eye(3)[[1, 2, 0, 1, 2, 0]]
    assert not torch.allclose(p.mean(other), before_mean)
    with torch.no_grad():
        p.heads.weight[1].add_(1.0)  # task "b"'s actor head
        ac.value_head.heads.bias[1].add_(1.0)
    after_mean, after_v = p.mean(obs), ac.value(obs)
    is_b = obs[:, 6] == 1
    torch.testing.assert_close(after_mean[~is_b], before_mean[~is_b])
    torch.testing.assert_close(after_v[~is_b], before_v[~is_b])
    assert not torch.allclose(after_mean[is_b], before_mean[is_b])
    torch.testing.assert_close(after_v[is_b], before_v[is_b] + 1.0)
    path = tmp_path / "policy.safetensors"
    save_policy(p, path)
    q = load_policy(path)
    assert q.config.task_heads and q.num_tasks == 3
    np.testing.assert_array_equal(p.predict(obs), q.predict(obs))


def test_task_heads_need_a_task_one_hot():
    with pytest.raises(ConfigError, match="policy.task_heads needs .* got 0 tasks"):
        _policy(task_heads=True)
    with pytest.raises(ConfigError, match="value_task_heads needs .* got 5 tasks for obs_dim 5"):
        ActorCritic(_policy(tasks=tuple("abcde")), value_task_heads=True)


class LinearChunkPolicy(ChunkPolicy):
    """The smallest family: one linear layer, L1 loss. Registered by the fixture below."""

    family = "test-linear"

    def __init__(self, config: PolicyConfig):
        super().__init__(config)
        self.out = nn.Linear(self.input_dim, config.chunk_size * config.action_dim)

    def mean_chunk(self, obs_in, task=None):
        return self.out(obs_in).view(-1, self.chunk_size, self.config.action_dim)

    def loss(self, batch):
        err = self.mean(batch["obs"]) - self.normalizer.normalize_actions(batch["actions"])
        return err.abs()[batch["mask"]].mean()


@pytest.fixture
def linear_family():
    saved = dict(FAMILIES)
    yield register_family(LinearChunkPolicy)
    FAMILIES.clear()
    FAMILIES.update(saved)


def test_a_registered_family_trains_with_bc_and_wraps_in_actor_critic(linear_family, tmp_path):
    t = np.arange(60, dtype=np.float32)
    obs = np.stack([np.sin(t / 8), np.cos(t / 8), t / 60], 1)
    ep = Episode(obs, 2 * obs[:, :2] + 1, np.zeros(60, np.float32), t == 59, "a", 0, 0, True)
    windows = make_chunk_windows([ep], 3)
    torch.manual_seed(0)
    policy = linear_family(PolicyConfig(obs_dim=3, action_dim=2, chunk_size=3))
    policy.normalizer.fit(windows.obs, windows.actions[windows.mask])
    opt = torch.optim.Adam(policy.parameters(), lr=0.05)
    gen = torch.Generator().manual_seed(0)
    losses = []
    for _ in range(150):
        o, a, m = windows.sample(32, gen)
        loss = policy.loss({"obs": o, "actions": a, "mask": m})
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert np.mean(losses[-10:]) < 0.3 * np.mean(losses[:10])

    save_policy(policy, tmp_path / "bc.safetensors")
    assert type(load_policy(tmp_path / "bc.safetensors")) is LinearChunkPolicy
    ac = load_actor_critic(tmp_path / "bc.safetensors", value_hidden=(8,))
    o, a, m = windows.sample(5, gen)
    chunk = ac.normalizer.normalize_actions(a)
    assert ac.log_prob(o, chunk, m).shape == (5,) and ac.value(o).shape == (5,)
    np.testing.assert_array_equal(ac.predict(o), policy.predict(o))
    save_policy(ac, tmp_path / "rl.safetensors")
    back = load_policy(tmp_path / "rl.safetensors")
    assert isinstance(back.policy, LinearChunkPolicy)
    assert torch.equal(back.value(o), ac.value(o))
    with pytest.raises(ValueError, match="'test-linear' is empty or already registered"):
        register_family(type("Other", (LinearChunkPolicy,), {}))


def test_calling_a_policy_gives_its_env_space_chunk_with_gradients():
    from pathlib import Path

    from chunkrl.policies import load_policy

    policy = load_policy(Path(__file__).parent / "data" / "bc_tiny.safetensors")
    obs = torch.zeros(3, policy.config.obs_dim)
    chunk = policy(obs)
    assert chunk.shape == (3, policy.chunk_size, policy.config.action_dim)
    assert torch.equal(chunk.detach(), torch.as_tensor(policy.predict(obs.numpy())))
    chunk.sum().backward()
    assert any(p.grad is not None for p in policy.parameters())


def test_every_family_counts_its_network_evaluations():
    """Compute accounting for the non-diffusion families too: one evaluation a row, so open
    loop over 4-action chunks spends 0.25 a step and closed loop 1 (a fine-tune's ActorCritic
    counts through its policy)."""
    from chunkrl.eval import evaluate, summarize_results
    from chunkrl.policies import load_actor_critic

    path = Path(__file__).parent / "data" / "bc_tiny.safetensors"
    for policy in (load_policy(path), load_actor_critic(path)):
        for executor, per_step in (("open_loop", 0.25), ("closed_loop", 1.0)):
            runs = evaluate(
                policy,
                "metaworld/mt10",
                1,
                tasks=["reach-v3"],
                executor=executor,
                progress=False,
                max_episode_steps=20,
            )
            assert summarize_results(runs)["mean"]["evaluations_per_step"] == per_step


@pytest.mark.parametrize("background", [False, True])
def test_a_save_that_fails_before_its_rename_leaves_the_old_file_whole(
    tmp_path, monkeypatch, background
):
    """A write that dies before `os.replace` (a kill, a full disk) leaves the previous
    checkpoint loadable bit for bit and no temp file; in the background (`WriteBehind`) the
    failure comes back from the next flush."""
    import os

    import chunkrl.core.io as io

    path = tmp_path / "policy.safetensors"
    first = _policy()
    save_policy(first, path)
    before = path.read_bytes()
    second = _policy()
    with torch.no_grad():
        for w in second.parameters():
            w.add_(1.0)
    assert not all(torch.equal(a, b) for a, b in zip(first.parameters(), second.parameters()))

    def refused(src, dst):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(io.os, "replace", refused)
    writer = WriteBehind() if background else None
    with pytest.raises(OSError, match="No space left"):
        save_tensors(path, second.state_dict(), {"n": 2}, writer)
        if writer is not None:
            writer.flush()
    monkeypatch.setattr(io.os, "replace", os.replace)
    assert path.read_bytes() == before
    loaded = load_policy(path)
    assert all(torch.equal(a, b) for a, b in zip(first.parameters(), loaded.parameters()))
    assert sorted(f.name for f in tmp_path.iterdir()) == ["policy.json", path.name]


def test_a_checkpoint_is_read_through_one_open_of_its_file(tmp_path, monkeypatch):
    """A run replaces its checkpoints (atomic renames) while `chunkrl eval` or a report reads
    them: a reader that opens the path twice (safetensors' `safe_open`: header, then data)
    can get one file's checksum with the next one's tensors and call a good file corrupt.
    Here the file is replaced between any two opens: the read must see only the first."""
    import builtins

    from chunkrl.core import io as core_io

    path, other = tmp_path / "live.safetensors", tmp_path / "next.safetensors"
    save_tensors(path, {"x": torch.zeros(64)}, {"step": 1})
    save_tensors(other, {"x": torch.ones(64)}, {"step": 2})
    opens = []

    def open_then_replace(file, *args, **kwargs):
        handle = builtins.open(file, *args, **kwargs)
        if Path(file) == path and not opens:
            opens.append(file)
            os.replace(other, path)  # the run's next checkpoint lands now
        return handle

    monkeypatch.setattr(core_io, "open", open_then_replace, raising=False)
    tensors, meta = load_tensors(path)
    assert opens and meta == {"step": 1} and torch.equal(tensors["x"], torch.zeros(64))
    assert load_tensors(path)[1] == {"step": 2}  # the next read: the new file, whole
    truncated = tmp_path / "short.safetensors"
    truncated.write_bytes(path.read_bytes()[:12])
    with pytest.raises(CheckpointError, match="short.safetensors is corrupt or not a safetensors"):
        read_tensor_meta(truncated)
