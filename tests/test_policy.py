import numpy as np
import pytest
import torch

from chunkrl.core import CheckpointError, ConfigError, EnvError
from chunkrl.policies import (
    GaussianChunkHead,
    MLPChunkPolicy,
    MLPPolicyConfig,
    load_policy,
    save_policy,
)


def _policy(**kw):
    torch.manual_seed(0)
    return MLPChunkPolicy(
        MLPPolicyConfig(obs_dim=5, action_dim=2, chunk_size=3, hidden=(16, 16), **kw)
    )


def test_predict_shape_and_obs_check():
    p = _policy()
    assert p.predict(np.zeros((7, 5))).shape == (7, 3, 2)
    with pytest.raises(EnvError, match=r"expects \(B, 5\)"):
        p.predict(np.zeros((7, 6)))


def test_invalid_config():
    with pytest.raises(ConfigError, match="policy.chunk_size"):
        MLPChunkPolicy(MLPPolicyConfig(obs_dim=5, action_dim=2, chunk_size=0))


def test_chunk_log_prob_is_sum_over_all_dims():
    head = GaussianChunkHead(3, 2, init_log_std=0.0)
    mean = torch.zeros(1, 3, 2)
    dist = head.distribution(mean)
    x = torch.ones(1, 3, 2)
    expected = 6 * (-0.5 * 1.0 - 0.5 * np.log(2 * np.pi))
    assert head.log_prob(dist, x).item() == pytest.approx(expected, rel=1e-6)
    mask = torch.tensor([[True, True, False]])
    assert head.log_prob(dist, x, mask).item() == pytest.approx(expected * 4 / 6, rel=1e-6)


def test_checkpoint_round_trip(tmp_path):
    p = _policy()
    p.normalizer.obs_mean.fill_(0.3)
    with torch.no_grad():
        p.gaussian.log_std.fill_(-0.7)
    path = tmp_path / "ckpt" / "policy.safetensors"
    save_policy(p, path)
    assert path.with_suffix(".json").exists()
    q = load_policy(path)
    obs = np.random.default_rng(0).normal(size=(4, 5))
    np.testing.assert_array_equal(p.predict(obs), q.predict(obs))
    torch.testing.assert_close(q.gaussian.log_std, p.gaussian.log_std)
    assert q.config == p.config
    assert not any(f.name.endswith(".tmp") for f in path.parent.iterdir())


def test_corrupt_and_missing_checkpoint(tmp_path):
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


def test_metaworld_relative_features(tmp_path):
    """The features are the hand/object/goal differences in 10 cm units, appended after the
    normalised observation, and survive a checkpoint round trip."""
    torch.manual_seed(0)
    cfg = MLPPolicyConfig(obs_dim=49, action_dim=4, hidden=(16,), obs_features="metaworld_relative")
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
    assert q.config.obs_features == "metaworld_relative"
    np.testing.assert_array_equal(p.predict(obs), q.predict(obs))


def test_obs_features_errors():
    with pytest.raises(ConfigError, match="policy.obs_features: unknown feature set 'xyz'"):
        _policy(obs_features="xyz")
    with pytest.raises(ConfigError, match="reads observation dims up to 39"):
        _policy(obs_features="metaworld_relative")  # obs_dim 5


def test_task_heads_pick_the_output_layer_by_the_one_hot(tmp_path):
    """With task heads, a task's actions and value depend only on its own output layer: moving
    another task's head changes nothing for it; the checkpoint keeps the heads."""
    torch.manual_seed(0)
    cfg = MLPPolicyConfig(
        obs_dim=8,
        action_dim=2,
        chunk_size=3,
        hidden=(16, 16),
        tasks=("a", "b", "c"),
        task_heads=True,
        value_task_heads=True,
    )
    p = MLPChunkPolicy(cfg)
    obs = torch.randn(6, 8)
    obs[:, 5:] = torch.eye(3)[[0, 1, 2, 0, 1, 2]]
    before_mean, before_v = p.mean(obs), p.value(obs)
    # the same input under two tasks gives two different chunks
    other = obs.clone()
    other[:, 5:] = torch.eye(3)[[1, 2, 0, 1, 2, 0]]
    assert not torch.allclose(p.mean(other), before_mean)
    with torch.no_grad():
        p.heads.weight[1].add_(1.0)  # task "b"'s actor head
        p.value_head.heads.bias[1].add_(1.0)
    after_mean, after_v = p.mean(obs), p.value(obs)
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
    with pytest.raises(
        ConfigError, match="policy.value_task_heads needs .* got 5 tasks for obs_dim 5"
    ):
        _policy(value_task_heads=True, tasks=tuple("abcde"))


def test_adding_task_heads_to_a_trained_policy_keeps_its_actions():
    """Actor heads start as copies of the shared output layer (same actions, every task);
    the value head is rebuilt; one head moved changes only its own task."""
    torch.manual_seed(0)
    cfg = MLPPolicyConfig(
        obs_dim=8, action_dim=2, chunk_size=3, hidden=(16, 16), tasks=tuple("abc")
    )
    p = MLPChunkPolicy(cfg)
    with torch.no_grad():
        p.normalizer.obs_std.fill_(2.0)
    q = p.with_task_heads(actor=True, value=True)
    assert q.config.task_heads and q.config.value_task_heads and not p.config.task_heads
    obs = torch.randn(6, 8)
    obs[:, 5:] = torch.eye(3)[[0, 1, 2, 0, 1, 2]]
    torch.testing.assert_close(q.mean(obs), p.mean(obs))
    torch.testing.assert_close(q.normalizer.obs_std, p.normalizer.obs_std)
    assert q.value(obs).shape == (6,)
    with torch.no_grad():
        q.heads.bias[2].add_(1.0)
    is_c = obs[:, 7] == 1
    torch.testing.assert_close(q.mean(obs)[~is_c], p.mean(obs)[~is_c])
    assert q.with_task_heads(actor=True, value=True) is q
    with pytest.raises(ConfigError, match="policy.task_heads needs"):
        _policy().with_task_heads(actor=True)
