"""The CLI end to end on a tiny budget, and its one-line errors for bad input."""

import json
import subprocess
import sys

import pytest

from chunkrl.cli import main


def run_cli(*args, cwd=None):
    return subprocess.run(
        [sys.executable, "-m", "chunkrl.cli", *args],
        capture_output=True,
        text=True,
        cwd=cwd,
        timeout=300,
    )


@pytest.mark.slow
def test_cli_end_to_end(tmp_path, capsys, monkeypatch):
    """collect -> train -> eval -> finetune; the first through `python -m chunkrl.cli` in a
    subprocess (the entry point), the rest through `main` here (a subprocess costs ~4 s of
    imports each)."""
    demos = tmp_path / "d.h5"
    r = run_cli(
        "collect", "--env", "metaworld/mt10", "--episodes-per-task", "2", "--out", str(demos)
    )
    assert r.returncode == 0, r.stderr
    assert "expert success" in r.stdout and demos.exists()
    run = tmp_path / "run"
    monkeypatch.chdir(tmp_path)  # the dataset by a relative path: its file records it absolute
    rc = main(
        ["train", "--dataset", demos.name, "--run.run-dir", str(run), "--optim.steps", "200"]
        + ["--policy.hidden", "64", "64", "--eval.episodes", "1", "--run.no-progress"]
    )
    assert rc == 0 and "| **mean** | 10 |" in capsys.readouterr().out
    for f in [
        "config.json",
        "policy.safetensors",
        "policy.json",
        "eval/results.json",
        "eval/results.md",
        "eval/success.png",
        "checkpoints/last_state.safetensors",
    ]:
        assert (run / f).exists(), f
    assert list((run / "tb").glob("events.*"))
    rc = main(
        ["eval", "--checkpoint", str(run / "policy.safetensors"), "--episodes", "1"]
        + ["--tasks", "reach-v3", "--executor", "temporal_ensemble", "--video", "1"]
        + ["--max-episode-steps", "100", "--no-progress"]  # every step is rendered
    )
    assert rc == 0
    assert list((run / "eval_temporal_ensemble_reach-v3" / "videos").glob("reach-v3_seed*.mp4"))
    ppo = tmp_path / "ppo"
    rc = main(
        ["finetune", "--preset", "mt10-500k", "--init", str(run / "policy.safetensors")]
        + ["--run.run-dir", str(ppo), "--run.num-workers", "0", "--env.tasks", "reach-v3"]
        + ["--env.envs-per-task", "1", "--env.max-envs-per-task", "1", "--ppo.steps", "300"]
        + ["--eval.every", "0", "--eval.final-episodes", "1", "--run.no-progress"]
    )
    assert rc == 0 and "rollout throughput" in capsys.readouterr().out
    assert (ppo / "learning_curve.png").exists()
    # each policy file says how its run evaluated it: `chunkrl eval`'s defaults
    from chunkrl.core.io import read_tensor_meta

    assert read_tensor_meta(run / "policy.safetensors")["extra"]["executor"] == "open_loop"
    extra = read_tensor_meta(ppo / "policy.safetensors")["extra"]
    assert (extra["executor"], extra["n_exec"]) == ("open_loop", 4)
    assert extra["dataset"] == str(demos.resolve())  # a finetune may run from elsewhere
    # a trainer's results.json says how its evaluation ran, as `chunkrl eval`'s does
    bc_meta = json.loads((run / "eval/results.json").read_text())["meta"]
    ppo_meta = json.loads((ppo / "eval/results.json").read_text())["meta"]
    assert (bc_meta["seed_base"], bc_meta["max_episode_steps"], len(bc_meta["tasks"])) == (
        1_000_000,
        500,
        10,
    )
    assert ppo_meta["tasks"] == ["reach-v3"] and ppo_meta["executor_kwargs"] == {"n_exec": 4}
    # a BC run's learning curve is against updates, a finetune's against env steps
    assert json.loads((run / "learning_curve.json").read_text())["x"] == "update"
    assert "x" not in json.loads((ppo / "learning_curve.json").read_text())
    demos.rename(tmp_path / "moved.h5")
    rc = main(
        ["finetune", "--init", str(run / "policy.safetensors"), "--run.no-progress"]
        + ["--run.run-dir", str(tmp_path / "ppo2")]
    )
    assert "d.h5, recorded in it) are not there; pass --bc.demos" in _one_line_error(capsys, rc)


def _one_line_error(capsys, rc):
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert err.startswith("error: ") and "\n" not in err, err
    return err


def test_cli_unknown_env(tmp_path, capsys):
    rc = main(["collect", "--env", "metaworld/bogus", "--out", str(tmp_path / "x.h5")])
    assert "unknown env 'metaworld/bogus'" in _one_line_error(capsys, rc)
    assert not (tmp_path / "x.h5").exists()


def test_cli_missing_and_corrupt_dataset(tmp_path, capsys):
    rc = main(
        ["train", "--dataset", str(tmp_path / "none.h5"), "--run.run-dir", str(tmp_path / "r")]
    )
    assert "none.h5 does not exist" in _one_line_error(capsys, rc)
    bad = tmp_path / "bad.h5"
    bad.write_text("garbage")
    rc = main(["train", "--dataset", str(bad), "--run.run-dir", str(tmp_path / "r")])
    assert "bad.h5 is not a readable HDF5" in _one_line_error(capsys, rc)
    assert not (tmp_path / "r").exists()


def test_cli_invalid_config_value(mt10_demos, tmp_path, capsys):
    rc = main(
        [
            "train",
            "--dataset",
            str(mt10_demos),
            "--run.run-dir",
            str(tmp_path / "r"),
            "--optim.batch-size",
            "0",
        ]
    )
    assert "optim.batch_size must be >= 1" in _one_line_error(capsys, rc)
    for seed in ("-1", str(2**64)):  # numpy and torch raised tracebacks after config.json
        rc = main(
            ["train", "--dataset", str(mt10_demos), "--run.run-dir", str(tmp_path / "s")]
            + ["--run.seed", seed]
        )
        assert "run.seed must be in [0, 2**63)" in _one_line_error(capsys, rc)
        assert not (tmp_path / "s").exists()
    rc = main(["collect", "--episodes-per-task", "0", "--out", str(tmp_path / "y.h5")])
    assert "episodes_per_task" in _one_line_error(capsys, rc)
    rc = main(["collect", "--max-attempts-factor", "0", "--out", str(tmp_path / "y.h5")])
    assert "max_attempts_factor must be >= 1, got 0" in _one_line_error(capsys, rc)
    for flag, value, says in (
        ("--envs-per-task", "0", "envs_per_task must be >= 1"),
        ("--ensemble-m", "nan", "--ensemble-m must be a finite number"),
        ("--n-exec", "0", "n_exec must be >= 1"),
    ):
        rc = main(["eval", "--checkpoint", str(tmp_path / "none.safetensors"), flag, value])
        assert says in _one_line_error(capsys, rc)
    for empty in (["--out", ""], ["--out="]):  # would have been the path ".", the cwd
        rc = main(["eval", "--checkpoint", str(tmp_path / "none.safetensors"), *empty])
        assert "--out is given an empty path" in _one_line_error(capsys, rc)
    # an empty string is a value where it means something: obs-features "" is "none"
    rc = main(["train", "--dataset", str(tmp_path / "no.h5"), "--policy.obs-features", ""])
    assert "no.h5 does not exist" in _one_line_error(capsys, rc)
    rc = main(["report", ""])  # a positional path too: not the current folder
    assert "an empty argument is given (as a path it would be" in _one_line_error(capsys, rc)
    # flags that would be accepted and then ignored, or contradict each other
    none = str(tmp_path / "none.safetensors")
    rc = main(["eval", "--checkpoint", none, "--no-expert-fixes"])
    assert "--no-expert-fixes is used only with --expert" in _one_line_error(capsys, rc)
    train = ["train", "--dataset", str(tmp_path / "no.h5")]
    rc = main([*train, "--run.resume", "--run.overwrite"])
    assert "run.resume and run.overwrite: pick one" in _one_line_error(capsys, rc)
    rc = main([*train, "--eval.episodes", "0", "--eval.video", "2"])
    assert "eval.video records final-evaluation episodes: eval.episodes is 0" in _one_line_error(
        capsys, rc
    )


def test_an_executor_setting_for_another_executor_is_refused(tmp_path, capsys):
    from chunkrl.policies import MLPChunkPolicy, save_policy
    from chunkrl.policies.mlp import MLPPolicyConfig

    ckpt = tmp_path / "p.safetensors"
    cfg = MLPPolicyConfig(obs_dim=39, action_dim=4, chunk_size=4, env="metaworld/reach-v3")
    save_policy(MLPChunkPolicy(cfg), ckpt)
    rc = main(["eval", "--checkpoint", str(ckpt), "--ensemble-m", "0.5", "--no-progress"])
    assert "--ensemble-m 0.5 is used only by --executor temporal_ensemble; open_loop runs" in (
        _one_line_error(capsys, rc)
    )


def test_cli_flag_parse_errors_are_one_line(capsys):
    rc = main(["train", "--optim.steps", "abc"])
    assert "Error parsing --optim.steps: invalid literal" in _one_line_error(capsys, rc)
    rc = main(["finetune", "--ppo.stepz", "3"])
    err = _one_line_error(capsys, rc)
    assert "--ppo.stepz" in err and "did you mean --ppo.steps?" in err
    assert err.endswith("see chunkrl finetune --help")
    rc = main(["eval", "--episodes"])
    assert "Missing value for argument '--episodes'" in _one_line_error(capsys, rc)
    rc = main(["train", "--optim.lrr", "-1e-3", "--run.resume", "maybe"])  # values, a stray word
    assert "Unrecognized options: --optim.lrr, maybe (did you mean --optim.lr?)" in (
        _one_line_error(capsys, rc)
    )
    with pytest.raises(SystemExit) as help_exit:
        main(["train", "--help"])
    help_text = capsys.readouterr().out
    assert help_exit.value.code == 0 and "--optim.steps" in help_text
    assert max(map(len, help_text.splitlines())) < 300  # wrapped as tyro wraps it


def test_tyros_plain_text_errors_condense_the_same_way():
    """tyro prints plain text where the output cannot encode its box (PYTHONIOENCODING=latin-1)."""
    from chunkrl.cli import _one_line

    plain = (
        "Unrecognized options\n----------\nUnrecognized options: --optim.stepz, 3\n----------\n"
        "Perhaps you meant:\n    --optim.steps INT\n        (default: 20000)\n----------\n"
        "For full helptext, run chunkrl train --help\n"
    )
    args = ["--optim.stepz", "3"]
    want = "Unrecognized options: --optim.stepz (did you mean --optim.steps?)"
    assert _one_line(plain, args) == want


def test_cli_checkpoint_obs_mismatch_and_corrupt(mt10_demos, tmp_path, capsys):
    rc = main(
        [
            "train",
            "--dataset",
            str(mt10_demos),
            "--run.run-dir",
            str(tmp_path / "r"),
            "--optim.steps",
            "10",
            "--eval.episodes",
            "0",
            "--run.no-progress",
        ]
    )
    assert rc == 0
    capsys.readouterr()
    ckpt = tmp_path / "r" / "policy.safetensors"
    rc = main(["eval", "--checkpoint", str(ckpt), "--env", "metaworld/reach-v3", "--episodes", "1"])
    assert "does not match env metaworld/reach-v3" in _one_line_error(capsys, rc)
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"xx")
    rc = main(["eval", "--checkpoint", str(bad)])
    assert "bad.safetensors is corrupt" in _one_line_error(capsys, rc)
    assert not (tmp_path / "eval_open_loop").exists()


def test_cli_eval_keeps_an_earlier_evaluation_and_refuses_bad_settings(
    mt10_demos, tmp_path, capsys
):
    import imageio.v2 as imageio

    run = tmp_path / "r"
    args = ["train", "--dataset", str(mt10_demos), "--run.run-dir", str(run), "--optim.steps", "10"]
    assert main([*args, "--eval.episodes", "0", "--run.no-progress"]) == 0
    ev = ["eval", "--checkpoint", str(run / "policy.safetensors"), "--tasks", "reach-v3"]
    ev += [
        "--max-episode-steps",
        "30",
        "--no-progress",
        "--num-workers",
        "0",
        "--out",
        str(tmp_path / "e"),
    ]
    assert main([*ev, "--episodes", "2", "--video", "2"]) == 0
    videos = sorted((tmp_path / "e" / "videos").glob("*.mp4"))
    assert len(videos) == 2 and imageio.get_reader(videos[0]).get_meta_data()["fps"] == 80
    capsys.readouterr()
    rc = main([*ev, "--episodes", "1"])
    assert "holds an evaluation (results.json); pass --overwrite" in _one_line_error(capsys, rc)
    assert main([*ev, "--episodes", "1", "--overwrite"]) == 0
    assert not list((tmp_path / "e" / "videos").glob("*.mp4"))  # no stale video beside it
    meta = json.loads((tmp_path / "e" / "results.json").read_text())["meta"]
    assert (meta["max_episode_steps"], meta["tasks"], meta["executor_kwargs"]["n_exec"]) == (
        30,
        ["reach-v3"],
        4,
    )
    capsys.readouterr()
    for bad, says in [
        (["--ensemble-m", "nan"], "--ensemble-m must be a finite number, got nan"),
        (["--perturb", "inf"], "--perturb must be a finite number (negative: pushed along"),
        (["--steer", "bid", "--bid-weak", "w.safetensors", "--bid-samples", "1"], "bid_samples"),
        (["--tasks", "reach-v3", "reach-v3"], "--tasks names a task twice"),
        (["--sample-steps", "0"], "sample_steps must be >= 1"),
        (["--steer", "ac", "--executor", "closed_loop"], "--steer ac runs the adaptive executor"),
        (["--ray-address", "auto"], "--ray-address is used only with --backend ray"),
        (["--sg-weight", "0.5"], "--sg-weight 0.5 is used only with --steer sg"),
        (["--steer", "sg", "--ac-tau", "0.9"], "--ac-tau 0.9 is used only with --steer ac"),
        (["--bid-rho", "0.9"], "--bid-rho 0.9 is used only with --steer bid"),
    ]:
        assert says in _one_line_error(capsys, main([*ev, "--episodes", "1", *bad]))
    rc = main(
        [
            *ev[:4],
            "button-press-topdown-v3",
            *ev[5:],
            "--episodes",
            "1",
            "--perturb",
            "1",
            "--overwrite",
        ]
    )
    assert "is not a free body placed where it is observed" in _one_line_error(capsys, rc)
    assert (tmp_path / "e" / "results.json").exists()  # a failed --overwrite keeps the earlier one
    from chunkrl.core.io import load_tensors, save_tensors

    tensors, meta = load_tensors(run / "policy.safetensors")
    meta["config"]["env"] = "metaworld/nope-v3"  # e.g. a plugin's env, CHUNKRL_PLUGINS unset
    save_tensors(tmp_path / "plugin.safetensors", tensors, meta)
    rc = main(["eval", "--checkpoint", str(tmp_path / "plugin.safetensors"), "--episodes", "1"])
    err = _one_line_error(capsys, rc)
    assert "plugin.safetensors was trained on metaworld/nope-v3, not an env here: " in err


def test_cli_refuses_overwrite_of_existing_demos(tmp_path, capsys):
    out = tmp_path / "d.h5"
    out.write_bytes(b"keep me")
    rc = main(["collect", "--out", str(out)])
    assert "exists" in _one_line_error(capsys, rc)
    assert out.read_bytes() == b"keep me"


@pytest.mark.parametrize("cmd", [["--help"], []])
def test_cli_usage(cmd, capsys):
    assert main(cmd) == 0
    assert "collect" in capsys.readouterr().out
