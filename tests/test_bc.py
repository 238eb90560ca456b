import json
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from chunkrl.algos import BCConfig, RunConfig, train_bc
from chunkrl.algos.bc import BCEvalConfig, BCOptimConfig, BCPolicyConfig
from chunkrl.core import ConfigError, EnvError, TrainingError
from chunkrl.core.io import load_tensors
from chunkrl.eval import evaluate
from chunkrl.policies import MLPChunkPolicy, load_policy
from chunkrl.policies.act import ACTSettings
from chunkrl.policies.diffusion import DiffusionSettings

SECTIONS = {
    "policy": BCPolicyConfig,
    "optim": BCOptimConfig,
    "run": RunConfig,
    "eval": BCEvalConfig,
}


def _cfg(demos, run_dir, **kw):
    """A small BC run; each keyword goes to the config section that has that field."""
    parts = {
        "policy": {"hidden": (64, 64)},
        "optim": {"steps": 300, "batch_size": 64},
        "run": {"run_dir": run_dir, "checkpoint_every": 100, "progress": False},
        "eval": {"episodes": 0},
    }
    top = {"log_every": 50}
    for k, v in kw.items():
        section = [s for s, c in SECTIONS.items() if k in c.__dataclass_fields__]
        (parts[section[0]] if section else top)[k] = v
    return BCConfig(dataset=demos, **top, **{s: SECTIONS[s](**f) for s, f in parts.items()})


def test_bc_loss_falls_on_real_demos(mt10_demos, tmp_path):
    r = train_bc(_cfg(mt10_demos, tmp_path / "run", steps=400, log_every=100))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "run" / "tb"))
    acc.Reload()
    losses = [e.value for e in acc.Scalars("bc/loss")]
    assert len(losses) == 4 and losses[-1] < 0.5 * losses[0]
    policy = load_policy(r["policy"])
    assert policy.config.env == "metaworld/mt10" and policy.config.obs_dim == 49
    # BC writes the plain policy: the RL heads are PPO's (ActorCritic)
    tensors, meta = load_tensors(r["policy"])
    assert type(policy) is MLPChunkPolicy and meta["actor_critic"] is None
    assert not any(k.startswith(("gaussian", "value_head")) for k in tensors)


def test_resume_continues_identically(mt10_demos, tmp_path):
    """Halted at update 130, between two log lines (every 50): the weights and the logged
    losses of the resumed run are the straight run's."""
    import json

    straight = train_bc(_cfg(mt10_demos, tmp_path / "a"))
    halted = train_bc(_cfg(mt10_demos, tmp_path / "b"), halt_at=130)
    assert halted["halted_at"] == 130
    resumed = train_bc(_cfg(mt10_demos, tmp_path / "b", resume=True))
    ta, _ = load_tensors(straight["policy"])
    tb, _ = load_tensors(resumed["policy"])
    for k in ta:
        torch.testing.assert_close(ta[k], tb[k], rtol=0, atol=0)
    curves = [json.loads((tmp_path / d / "learning_curve.json").read_text()) for d in "ab"]
    assert curves[0]["loss"] == curves[1]["loss"]


def test_a_resumed_runs_logs_and_timing_cover_the_whole_run(mt10_demos, tmp_path):
    """Halted at a step that logs and checkpoints: TensorBoard keeps that step's scalars (a
    resume purged them and never logged them again), and timing.json counts the time before
    the halt too."""
    import json

    train_bc(_cfg(mt10_demos, tmp_path / "a", steps=200))
    train_bc(_cfg(mt10_demos, tmp_path / "b", steps=200), halt_at=150)
    before = load_tensors(tmp_path / "b/checkpoints/last_state.safetensors")[1]["clock"]
    train_bc(_cfg(mt10_demos, tmp_path / "b", steps=200, resume=True))
    steps = [_tb_steps(tmp_path / d / "tb", "bc/loss") for d in "ab"]
    assert steps[0] == steps[1] == [50, 100, 150, 200]
    timing = json.loads((tmp_path / "b" / "timing.json").read_text())
    # 150 updates before the halt, 50 after: the resumed part alone would be a third of them
    assert timing["update"] > before["update"] > 0 and timing["total"] > before["total"]


def _tb_steps(folder, tag: str) -> list[int]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return [e.step for e in acc.Scalars(tag)]


def test_deterministic_for_seed(mt10_demos, tmp_path):
    a = train_bc(_cfg(mt10_demos, tmp_path / "a", steps=100))
    b = train_bc(_cfg(mt10_demos, tmp_path / "b", steps=100))
    ta, _ = load_tensors(a["policy"])
    tb, _ = load_tensors(b["policy"])
    assert all(torch.equal(ta[k], tb[k]) for k in ta)


def test_an_infinite_gradient_stops_the_run_before_its_step(mt10_demos, tmp_path, monkeypatch):
    """A finite loss whose gradient is infinite (sqrt at 0) takes no step: the run stops in
    one line and its last checkpoint holds the good weights of update 100."""
    from chunkrl.core import TrainingError

    calls, real = {"n": 0}, MLPChunkPolicy.loss

    def spiky(self, batch):
        calls["n"] += torch.is_grad_enabled()  # not the checkpoints' finite-output probes
        loss = real(self, batch)
        w = next(self.parameters())
        return loss + torch.sqrt(w - w.detach()).sum() if calls["n"] == 150 else loss

    monkeypatch.setattr(MLPChunkPolicy, "loss", spiky)
    with pytest.raises(TrainingError, match=r"non-finite grad_norm at update 150 .*last good"):
        train_bc(_cfg(mt10_demos, tmp_path / "g"))
    tensors, meta = load_tensors(tmp_path / "g/checkpoints/last_state.safetensors")
    assert meta["step"] == 100
    assert all(torch.isfinite(v).all() for k, v in tensors.items() if k.startswith("module."))


def test_weights_that_diverge_with_a_finite_loss_are_never_checkpointed(mt10_demos, tmp_path):
    """lr 1e30: the first step's loss is finite, the weights after it overflow every output.
    The run stops in one line before writing them."""
    from chunkrl.core import TrainingError

    cfg = _cfg(mt10_demos, tmp_path / "d", lr=1e30, lr_schedule="constant", checkpoint_every=1)
    with pytest.raises(TrainingError, match=r"non-finite loss after the update at update 1 .*none"):
        train_bc(cfg)
    # the first step's weights were finite and their actions not: no checkpoint holds them
    assert not (tmp_path / "d/checkpoints/last.safetensors").exists()


def test_refuses_to_overwrite_and_bad_config(mt10_demos, tmp_path):
    train_bc(_cfg(mt10_demos, tmp_path / "a", steps=50))
    before = (tmp_path / "a" / "policy.safetensors").read_bytes()
    with pytest.raises(ConfigError, match="exists"):
        train_bc(_cfg(mt10_demos, tmp_path / "a", steps=50))
    assert (tmp_path / "a" / "policy.safetensors").read_bytes() == before
    with pytest.raises(ConfigError, match="lr must be a finite number > 0"):
        train_bc(_cfg(mt10_demos, tmp_path / "c", lr=0.0))
    with pytest.raises(ConfigError, match="optim.lr must be a finite number > 0, got inf"):
        train_bc(_cfg(mt10_demos, tmp_path / "c", lr=float("inf")))
    with pytest.raises(ConfigError, match="optim.lr must be a finite number > 0, got 1e"):
        train_bc(_cfg(mt10_demos, tmp_path / "c", lr=1e39))  # finite, beyond float32
    with pytest.raises(ConfigError, match=r"optim.grad_clip must be a number > 0 \(inf: no"):
        train_bc(_cfg(mt10_demos, tmp_path / "c", grad_clip=float("nan")))
    train_bc(_cfg(mt10_demos, tmp_path / "noclip", steps=5, grad_clip=float("inf")))  # no clip
    with pytest.raises(ConfigError, match="policy.loss must be one of mse, l1, got 'nll'"):
        train_bc(_cfg(mt10_demos, tmp_path / "c", loss="nll"))
    assert not (tmp_path / "c").exists()


def test_a_run_that_stopped_before_its_first_checkpoint_says_how_to_rerun(mt10_demos, tmp_path):
    from chunkrl.algos.run_dir import start_run

    cfg = _cfg(mt10_demos, tmp_path / "a", steps=50)
    start_run(cfg)  # what a run that then failed (a NaN, a dead worker) leaves: config.json
    with pytest.raises(ConfigError, match="without a checkpoint to resume from; pass --run.ov"):
        train_bc(cfg)
    resumed = replace(cfg, run=replace(cfg.run, resume=True))
    with pytest.raises(ConfigError, match="before its first checkpoint: rerun with --run.overw"):
        train_bc(resumed)
    with pytest.raises(ConfigError, match="run.resume and run.overwrite: pick one"):
        train_bc(replace(resumed, run=replace(resumed.run, overwrite=True)))
    train_bc(replace(cfg, run=replace(cfg.run, overwrite=True)))
    other = tmp_path / "notes"  # a folder that is no run: nothing to start again there
    other.mkdir()
    (other / "todo.txt").write_text("x")
    with pytest.raises(ConfigError, match="notes exists and is not a chunkrl run folder; pick"):
        train_bc(_cfg(mt10_demos, other, steps=50))


def test_settings_typed_as_choices_and_an_overflowing_lr_are_one_line(mt10_demos, tmp_path):
    """The CLI's types check choices; a config from Python got cosine for "linear" (and a bad
    executor failed after training)."""
    for kw, says in (
        ({"lr_schedule": "linear"}, "optim.lr_schedule must be one of cosine, constant, got 'li"),
        ({"executor": "closed-loop"}, "eval.executor must be one of open_loop, closed_loop, te"),
    ):
        with pytest.raises(ConfigError, match=says):
            train_bc(_cfg(mt10_demos, tmp_path / "r", **kw))
        assert not (tmp_path / "r").exists()
    # AdamW's first step overflows float32 (a traceback from torch before): a stopped run
    with pytest.raises(TrainingError, match=r"non-finite optimizer step at update 1"):
        train_bc(_cfg(mt10_demos, tmp_path / "big", steps=5, lr=1e38))


def test_an_act_on_mt10_sees_the_whole_observation_the_task_one_hot_included(mt10_demos, tmp_path):
    """Its tokens came from MetaWorld's position slices: 12 of 49 columns, no task one-hot."""
    cfg = _cfg(mt10_demos, tmp_path / "act", steps=2)
    cfg.policy = BCPolicyConfig(family="act", act=ACTSettings(d_model=32, heads=2, enc_layers=1))
    policy = load_policy(train_bc(cfg)["policy"]).eval()
    covered = sorted(i for lo, hi in policy.config.token_slices.values() for i in range(lo, hi))
    assert covered == list(range(49))
    obs = torch.zeros(2, 49)
    obs[:, 39] = 1.0
    other = obs.clone()
    other[:, 39], other[:, 45] = 0.0, 1.0  # another task
    with torch.no_grad():
        assert not torch.equal(policy.mean(obs), policy.mean(other))


@pytest.mark.parametrize(
    ("policy", "says"),
    [
        (
            BCPolicyConfig(family="diffusion", diffusion=DiffusionSettings(obs_history=0)),
            r"^policy.diffusion.obs_history must be >= 1, got 0$",
        ),
        (
            BCPolicyConfig(family="act", act=ACTSettings(d_model=130, heads=4)),
            r"^policy.act.d_model 130 is not divisible by heads 4$",
        ),
    ],
)
def test_a_familys_bad_setting_is_named_as_the_cli_spells_it(mt10_demos, tmp_path, policy, says):
    cfg = _cfg(mt10_demos, tmp_path / "r")
    cfg.policy = policy
    with pytest.raises(ConfigError, match=says):
        train_bc(cfg)
    assert not (tmp_path / "r").exists()


def test_overwrite_deletes_only_a_run_folder_without_the_runs_inputs(mt10_demos, tmp_path):
    notes = tmp_path / "notes"
    notes.mkdir()
    (notes / "todo.txt").write_text("keep me")
    with pytest.raises(ConfigError, match="not a chunkrl run folder"):
        train_bc(_cfg(mt10_demos, notes, steps=5, overwrite=True))
    (notes / "config.json").write_text('{"model_type": "bert"}')  # another tool's folder
    with pytest.raises(ConfigError, match="not a chunkrl run folder"):
        train_bc(_cfg(mt10_demos, notes, steps=5, overwrite=True))
    assert (notes / "todo.txt").read_text() == "keep me"
    # a run folder that holds the dataset it trains on
    inside = tmp_path / "run_with_data"
    train_bc(_cfg(mt10_demos, inside, steps=5))
    demos = inside / "demos.h5"
    demos.write_bytes(mt10_demos.read_bytes())
    with pytest.raises(ConfigError, match="which holds dataset"):
        train_bc(_cfg(demos, inside, steps=5, overwrite=True))
    assert demos.exists()
    train_bc(_cfg(mt10_demos, inside, steps=5, overwrite=True))  # a plain run folder: replaced
    assert not demos.exists() and (inside / "policy.safetensors").exists()
    # a run folder holding another run (a fine-tune beside its BC start, say)
    train_bc(_cfg(mt10_demos, inside / "ft", steps=5))
    with pytest.raises(ConfigError, match=r"which holds another run \(.*ft\)"):
        train_bc(_cfg(mt10_demos, inside, steps=5, overwrite=True))
    assert (inside / "ft" / "policy.safetensors").exists()


def test_eval_rejects_mismatched_env(mt10_demos, tmp_path):
    r = train_bc(_cfg(mt10_demos, tmp_path / "a", steps=20, loss="l1"))
    policy = load_policy(r["policy"])
    assert policy.config.loss == "l1"
    with pytest.raises(EnvError, match="observation size 49 does not match env metaworld/push-v3"):
        evaluate(policy, "metaworld/push-v3", 1)


@pytest.mark.slow
def test_bc_policy_solves_easy_tasks(mt10_demos, tmp_path):
    """3 demos per task, 1500 updates: a real (small) policy must already solve the
    simplest MT10 tasks — a broken data pipeline or executor would score ~0."""
    r = train_bc(_cfg(mt10_demos, tmp_path / "a", steps=1500, hidden=(128, 128)))
    policy = load_policy(r["policy"])
    res = evaluate(
        policy,
        "metaworld/mt10",
        4,
        tasks=["drawer-close-v3", "button-press-topdown-v3"],
        num_workers=0,
        progress=False,
    )
    assert np.mean([x.success for x in res]) >= 0.5
    res_cl = evaluate(
        policy,
        "metaworld/mt10",
        2,
        tasks=["drawer-close-v3"],
        executor="closed_loop",
        num_workers=0,
        progress=False,
    )
    assert all(x.queries == x.length for x in res_cl)  # closed loop: one query per step
    res_ol = evaluate(
        policy, "metaworld/mt10", 2, tasks=["drawer-close-v3"], num_workers=0, progress=False
    )
    assert all(x.queries == -(-x.length // 4) for x in res_ol)  # open loop h=4


def test_scripted_expert_through_evaluate():
    from chunkrl.experts import ScriptedPolicy

    res = evaluate(
        ScriptedPolicy("metaworld/mt10"),
        "metaworld/mt10",
        3,
        tasks=["drawer-close-v3", "window-open-v3"],
        num_workers=0,
        progress=False,
    )
    assert all(r.success for r in res)
    assert all(r.queries == r.length for r in res)  # closed loop, one action per query


def test_evaluation_queries_the_policy_on_one_thread_whatever_the_caller_set():
    import torch

    from chunkrl.experts import ScriptedPolicy

    expert, seen = ScriptedPolicy("metaworld/mt10"), set()

    def source(obs, ids, ex):
        seen.add(torch.get_num_threads())
        return expert.predict(obs)

    before = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        evaluate(
            expert,
            "metaworld/mt10",
            1,
            tasks=["reach-v3"],
            num_workers=0,
            max_episode_steps=5,
            progress=False,
            chunk_source=source,
        )
        assert seen == {1} and torch.get_num_threads() == 2
    finally:
        torch.set_num_threads(before)


def test_evaluation_envs_kept_between_evaluations_give_the_same_episodes():
    """A trainer's evaluations reuse one set of envs: the episodes (goal seed -> length,
    return) must be those of fresh envs, whatever the number of envs per task."""
    from chunkrl.eval import eval_venv
    from chunkrl.experts import ScriptedPolicy

    expert, tasks = ScriptedPolicy("metaworld/mt10"), ["drawer-close-v3", "window-open-v3"]
    fresh = evaluate(expert, "metaworld/mt10", 3, tasks=tasks, num_workers=0, progress=False)
    venv = eval_venv(expert, "metaworld/mt10", tasks, envs_per_task=2, num_workers=0)
    try:
        for _ in range(2):  # the second call starts from the envs the first one left
            kept = evaluate(expert, "metaworld/mt10", 3, tasks=tasks, progress=False, venv=venv)
            assert [(r.task, r.seed, r.length, r.ret) for r in kept] == [
                (r.task, r.seed, r.length, r.ret) for r in fresh
            ]
        with pytest.raises(EnvError, match="another layout"):
            evaluate(expert, "metaworld/mt10", 3, tasks=tasks[::-1], progress=False, venv=venv)
    finally:
        venv.close()


def test_resume_refuses_a_changed_config(mt10_demos, tmp_path):
    train_bc(_cfg(mt10_demos, tmp_path / "a"), halt_at=100)
    with pytest.raises(
        ConfigError,
        match=r"differs from .* in: optim.lr \(a resume may change "
        r"the run.\* runtime settings, eval.episodes, eval.video\)",
    ):
        train_bc(_cfg(mt10_demos, tmp_path / "a", resume=True, lr=5e-4))
    # the final evaluation's settings may change (nothing learned depends on them), and the
    # folder's config.json then records the new ones
    train_bc(_cfg(mt10_demos, tmp_path / "a", resume=True, episodes=1), halt_at=200)
    assert json.loads((tmp_path / "a/config.json").read_text())["eval"]["episodes"] == 1
    with pytest.raises(ConfigError, match="last_state.safetensors not found"):
        train_bc(_cfg(mt10_demos, tmp_path / "b", resume=True))


def test_resume_takes_the_same_paths_however_spelled_and_refuses_a_damaged_state(
    mt10_demos, tmp_path, monkeypatch
):
    from chunkrl.core import CheckpointError
    from chunkrl.core.io import save_tensors

    train_bc(_cfg(mt10_demos, tmp_path / "a", steps=200), halt_at=100)
    monkeypatch.chdir(tmp_path)
    relative = Path(os.path.relpath(mt10_demos, tmp_path))  # from the new working folder
    assert str(relative) != str(mt10_demos)
    stale = tmp_path / "a/checkpoints/.last_state.safetensors.x1y2.tmp"  # a write a kill cut
    stale.write_bytes(b"partial")
    root_stale = tmp_path / "a/.config.json.12345.x1y2.tmp"  # beside the checkpoints too
    root_stale.write_bytes(b"{")
    train_bc(_cfg(relative, Path("a"), steps=200, resume=True))  # the same run, spelled anew
    assert not stale.exists() and not root_stale.exists()
    train_bc(_cfg(mt10_demos, tmp_path / "b", steps=200), halt_at=100)
    state = tmp_path / "b/checkpoints/last_state.safetensors"
    tensors, meta = load_tensors(state)
    save_tensors(state, tensors, {k: v for k, v in meta.items() if k != "curve"})
    with pytest.raises(CheckpointError, match=r"state.safetensors is incomplete or corrupt \(Key"):
        train_bc(_cfg(mt10_demos, tmp_path / "b", steps=200, resume=True))
    save_tensors(state, {k: v for k, v in tensors.items() if not k.startswith("optim.")}, meta)
    with pytest.raises(CheckpointError, match="holds 0 of its \\d+ optimiser tensors of 'opt'"):
        train_bc(_cfg(mt10_demos, tmp_path / "b", steps=200, resume=True))
    (tmp_path / "b/config.json").write_text("[1]")  # valid JSON of another kind
    with pytest.raises(ConfigError, match="b/config.json is not a JSON object$"):
        train_bc(_cfg(mt10_demos, tmp_path / "b", steps=200, resume=True))
    (tmp_path / "b/config.json").unlink()
    with pytest.raises(ConfigError, match="b/config.json not found"):
        train_bc(_cfg(mt10_demos, tmp_path / "b", steps=200, resume=True))


def test_task_heads_train_on_mt10_and_refuse_single_task_data(mt10_demos, tmp_path):
    r = train_bc(_cfg(mt10_demos, tmp_path / "mh", steps=400, log_every=100, task_heads=True))
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(tmp_path / "mh" / "tb"))
    acc.Reload()
    losses = [e.value for e in acc.Scalars("bc/loss")]
    assert losses[-1] < 0.5 * losses[0]
    policy = load_policy(r["policy"])
    assert policy.num_tasks == 10 and policy.heads.weight.shape == (10, 64, 16)
    assert not hasattr(policy, "value_head")

    from chunkrl.data.collect import CollectConfig, collect_demos

    single = tmp_path / "reach.h5"
    collect_demos(CollectConfig(env="metaworld/reach-v3", out=single, episodes_per_task=1))
    with pytest.raises(ConfigError, match=r"task_heads: the observations in .*reach.h5 do not end"):
        train_bc(_cfg(single, tmp_path / "bad", task_heads=True))


def test_bc_presets_validate_and_the_long_act_differs_only_in_its_updates():
    from dataclasses import asdict, replace

    from chunkrl.algos import BC_PRESETS

    for preset in BC_PRESETS.values():
        preset.validate()
    act, long_act = BC_PRESETS["aloha-act"], BC_PRESETS["aloha-act-18k"]
    assert long_act.optim.steps == 3 * act.optim.steps == 18_000
    assert asdict(replace(long_act, optim=act.optim)) == asdict(act)


def test_the_python_api_takes_paths_as_str(mt10_demos, tmp_path):
    train_bc(_cfg(str(mt10_demos), str(tmp_path / "s"), steps=5))
    assert (tmp_path / "s" / "policy.safetensors").exists()


def test_another_familys_settings_are_said_to_be_unused(mt10_demos, tmp_path, caplog):
    cfg = _cfg(mt10_demos, tmp_path / "r", steps=5)
    cfg.policy.act = ACTSettings(d_model=64)  # the family stays mlp
    train_bc(cfg)
    said = [r.getMessage() for r in caplog.records if "not used" in r.getMessage()]
    assert said == ["policy.act settings are not used: policy.family is mlp"]


def test_shared_settings_a_family_lacks_are_said_to_be_unused(caplog):
    """ACT brings its own loss and sizes: `--policy.loss l1 --policy.hidden 8` did nothing,
    silently."""
    from chunkrl.algos.bc import BCPolicyConfig, _warn_unused_shared
    from chunkrl.policies import FAMILIES

    p = BCPolicyConfig(family="act", loss="l1", hidden=(8,))
    _warn_unused_shared(p, FAMILIES["act"].config_cls.__dataclass_fields__)
    said = [r.getMessage() for r in caplog.records if "not used" in r.getMessage()]
    assert said == ["policy.hidden, policy.loss not used: the act family has no such setting"]
    caplog.clear()
    _warn_unused_shared(
        BCPolicyConfig(family="act"), FAMILIES["act"].config_cls.__dataclass_fields__
    )
    assert not caplog.records


def test_resume_refuses_inputs_whose_contents_changed(mt10_demos, tmp_path):
    import shutil

    demos = shutil.copy(mt10_demos, tmp_path / "d.h5")
    train_bc(_cfg(Path(demos), tmp_path / "a", steps=200), halt_at=100)
    shutil.copy(Path(__file__).parent / "data" / "mt10_2.h5", demos)  # other demos, same path
    with pytest.raises(ConfigError, match="--run.resume: dataset changed since .*a started"):
        train_bc(_cfg(Path(demos), tmp_path / "a", steps=200, resume=True))


def test_resume_from_another_folder_reads_the_relative_paths_the_run_started_with(
    mt10_demos, tmp_path, monkeypatch
):
    import shutil

    (tmp_path / "start").mkdir()
    shutil.copy(mt10_demos, tmp_path / "start" / "d.h5")
    monkeypatch.chdir(tmp_path / "start")
    train_bc(_cfg(Path("d.h5"), Path("run"), steps=200), halt_at=100)
    monkeypatch.chdir(tmp_path)  # elsewhere: the same files by other spellings
    train_bc(_cfg(tmp_path / "start" / "d.h5", Path("start/run"), steps=200, resume=True))
    shutil.copy(mt10_demos, tmp_path / "d.h5")  # another file of the same name, here
    with pytest.raises(ConfigError, match="differs from .* in: dataset"):
        train_bc(_cfg(Path("d.h5"), Path("start/run"), steps=200, resume=True))


TINY_FAMILIES = {
    "act": lambda: BCPolicyConfig(
        family="act", act=ACTSettings(d_model=32, heads=2, enc_layers=1, ff_dim=64)
    ),
    "diffusion": lambda: BCPolicyConfig(
        family="diffusion", diffusion=DiffusionSettings(mlp_hidden=(64, 64), time_dim=16)
    ),
}


def _tiny(family, demos, run_dir, **kw):
    cfg = _cfg(demos, run_dir, steps=30, checkpoint_every=10, log_every=10, **kw)
    cfg.policy = TINY_FAMILIES[family]()
    return cfg


@pytest.mark.parametrize("family", sorted(TINY_FAMILIES))
def test_other_families_stop_on_an_infinite_gradient_with_the_last_good_checkpoint(
    family, mt10_demos, tmp_path, monkeypatch
):
    """As the MLP's test above, for ACT (dropout, CVAE) and diffusion (EMA weights): update 15
    takes no step, and the checkpoint of update 10 holds finite weights, EMA ones included."""
    from chunkrl.policies import FAMILIES

    cls = FAMILIES[family]
    calls, real = {"n": 0}, cls.loss

    def spiky(self, batch):
        calls["n"] += torch.is_grad_enabled()
        loss = real(self, batch)
        w = next(self.parameters())
        return loss + torch.sqrt(w - w.detach()).sum() if calls["n"] == 15 else loss

    monkeypatch.setattr(cls, "loss", spiky)
    with pytest.raises(TrainingError, match=r"non-finite grad_norm at update 15 .*last good"):
        train_bc(_tiny(family, mt10_demos, tmp_path / "g"))
    tensors, meta = load_tensors(tmp_path / "g/checkpoints/last_state.safetensors")
    assert meta["step"] == 10
    weights = {k: v for k, v in tensors.items() if k.startswith("module.")}
    assert all(torch.isfinite(v).all() for v in weights.values())
    if family == "diffusion":
        assert any(".ema_net." in k for k in weights)
    assert not (tmp_path / "g/policy.safetensors").exists()


@pytest.mark.parametrize("family", sorted(TINY_FAMILIES))
def test_other_families_are_deterministic_and_resume_identically(family, mt10_demos, tmp_path):
    """ACT draws dropout masks and CVAE noise from the global generator, diffusion its steps
    and noise: two runs with one seed give the same weights, and so does a run halted at
    update 15 (between checkpoints 10 and 20: it resumes from its halt) and resumed."""
    a = train_bc(_tiny(family, mt10_demos, tmp_path / "a"))
    b = train_bc(_tiny(family, mt10_demos, tmp_path / "b"))
    train_bc(_tiny(family, mt10_demos, tmp_path / "c"), halt_at=15)
    c = train_bc(_tiny(family, mt10_demos, tmp_path / "c", resume=True))
    ta = load_tensors(a["policy"])[0]
    for other in (b, c):
        tb = load_tensors(other["policy"])[0]
        assert ta.keys() == tb.keys()
        for k in ta:
            torch.testing.assert_close(ta[k], tb[k], rtol=0, atol=0)


def test_a_family_that_stacks_observations_trains_on_stacked_windows(mt10_demos, tmp_path):
    """A family (e.g. a plugin's) whose config stacks two observations by default gets
    two-frame windows and keeps obs_frames 2 in its checkpoint (BC reset it to 1)."""
    from dataclasses import dataclass

    from chunkrl.policies import FAMILIES, MLPPolicyConfig, register_family

    @dataclass
    class TwoFrames(MLPPolicyConfig):
        obs_frames: int = 2

    class Stacked(MLPChunkPolicy):
        family = "test-two-frames"
        config_cls = TwoFrames

    saved = dict(FAMILIES)
    register_family(Stacked)
    try:
        cfg = _cfg(mt10_demos, tmp_path / "s", steps=5, family="test-two-frames")
        policy = load_policy(train_bc(cfg)["policy"])
        assert type(policy) is Stacked and policy.config.obs_frames == 2
        assert policy.config.obs_dim == 2 * 49
    finally:
        FAMILIES.clear()
        FAMILIES.update(saved)
    with pytest.raises(ConfigError, match=r"'test-two-frames' unknown; .*CHUNKRL_PLUGINS"):
        train_bc(_cfg(mt10_demos, tmp_path / "t", steps=5, family="test-two-frames"))


def test_a_run_killed_between_checkpoints_resumes_as_the_straight_run(
    mt10_demos, tmp_path, monkeypatch
):
    """Killed at update 170 (checkpoints every 100, logs every 50: TensorBoard already holds
    the point of update 150, past the checkpoint): the resumed run redoes 101-170, and its
    weights, losses and TensorBoard steps are the straight run's."""
    import json

    import chunkrl.algos.bc as bc

    straight = train_bc(_cfg(mt10_demos, tmp_path / "a"))
    real, calls = bc._bc_update, {"n": 0}

    def killed(*args, **kw):
        calls["n"] += 1
        if calls["n"] == 171:
            raise KeyboardInterrupt
        return real(*args, **kw)

    monkeypatch.setattr(bc, "_bc_update", killed)
    with pytest.raises(KeyboardInterrupt):
        train_bc(_cfg(mt10_demos, tmp_path / "b"))
    monkeypatch.setattr(bc, "_bc_update", real)
    assert load_tensors(tmp_path / "b/checkpoints/last_state.safetensors")[1]["step"] == 100
    resumed = train_bc(_cfg(mt10_demos, tmp_path / "b", resume=True))
    ta, tb = load_tensors(straight["policy"])[0], load_tensors(resumed["policy"])[0]
    for k in ta:
        torch.testing.assert_close(ta[k], tb[k], rtol=0, atol=0)
    curves = [json.loads((tmp_path / d / "learning_curve.json").read_text()) for d in "ab"]
    assert curves[0]["loss"] == curves[1]["loss"]
    assert _tb_steps(tmp_path / "b" / "tb", "bc/loss") == [50, 100, 150, 200, 250, 300]
