"""Where the commands write: nothing a user has is replaced or deleted unasked, a path that
cannot be written is one line before any work, and Ctrl-C is one line too."""

import os
import shutil
import stat
from pathlib import Path

import pytest

import chunkrl.cli as cli
from chunkrl.cli import main
from chunkrl.core.io import atomic_write_bytes
from chunkrl.policies import load_policy, save_policy

DATA = Path(__file__).parent / "data"
DEMOS = DATA / "mt10_2.h5"
BC = DATA / "bc_tiny.safetensors"


def _one_line_error(capsys, rc, code: int = 2) -> str:
    err = capsys.readouterr().err.strip()
    assert rc == code and len(err.splitlines()) == 1, err
    return err


def test_written_files_get_the_mode_open_would_give_them(tmp_path):
    # a temp file is made 0600; the renamed result must be readable as any other file is
    umask = os.umask(0)
    os.umask(umask)
    atomic_write_bytes(tmp_path / "a.json", b"{}")
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o666 & ~umask


def test_eval_writes_each_checkpoint_of_a_run_to_its_own_folder(tmp_path, caplog):
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    policy = load_policy(BC)
    policy.config.env = "metaworld/mt10-elsewhere"  # as if trained on another suite
    save_policy(policy, run / "policy.safetensors")
    shutil.copy(BC, run / "checkpoints" / "policy_0000010.safetensors")
    args = ["--env", "metaworld/mt10", "--tasks", "reach-v3", "--episodes", "1", "--no-progress"]
    assert main(["eval", "--checkpoint", str(run / "policy.safetensors"), *args]) == 0
    early = run / "checkpoints" / "policy_0000010.safetensors"
    assert main(["eval", "--checkpoint", str(early), *args]) == 0
    assert main(["eval", "--checkpoint", str(early), *args, "--perturb", "0.5"]) == 0
    assert (run / "eval_open_loop_metaworld-mt10_reach-v3" / "results.json").exists()
    assert (run / "eval_open_loop_policy_0000010_reach-v3" / "results.json").exists()
    assert (run / "eval_open_loop_policy_0000010_reach-v3_P0.5" / "results.json").exists()
    # a sweep of a steering setting: each value its own folder, the default's unnamed
    for tau in ("0.99", "0.9"):
        assert (
            main(["eval", "--checkpoint", str(early), *args, "--steer", "ac", "--ac-tau", tau]) == 0
        )
    assert (run / "eval_ac_policy_0000010_reach-v3" / "results.json").exists()
    assert (run / "eval_ac_tau0.9_policy_0000010_reach-v3" / "results.json").exists()
    from chunkrl.cli import EvalConfig, _non_default_settings

    ema = EvalConfig(steer="ema", ema_lambda=0.3)  # a method that is its own executor: once
    assert _non_default_settings(ema, "ema") == ["lam0.3"]
    near = EvalConfig(steer="ac", ac_tau=0.9999999)  # not rounded into another value's folder
    assert _non_default_settings(near, "adaptive") == ["tau0.9999999"]
    # evaluating a policy on another env than its own is allowed (zero-shot rows), and said
    said = [r.getMessage() for r in caplog.records if "was trained on" in r.getMessage()]
    assert len(said) == 1, said  # the early checkpoint is the policy's own, on its own env
    assert said[0].endswith("trained on metaworld/mt10-elsewhere; evaluating it on metaworld/mt10")


def test_unwritable_or_wrong_paths_are_one_line_before_any_work(tmp_path, capsys):
    a_file = tmp_path / "demos.h5"
    shutil.copy(DEMOS, a_file)
    rc = main(["collect", "--env", "metaworld/reach-v3", "--out", str(a_file / "x.h5")])
    assert "is a file, not a folder" in _one_line_error(capsys, rc)
    rc = main(["collect", "--env", "metaworld/reach-v3", "--out", str(tmp_path), "--overwrite"])
    assert "is a folder; give the path of a file" in _one_line_error(capsys, rc)
    rc = main(["train", "--dataset", str(DEMOS), "--run.run-dir", str(a_file / "run")])
    assert "is a file, not a folder" in _one_line_error(capsys, rc)
    rc = main(["train", "--dataset", str(DEMOS), "--run.run-dir", str(a_file)])
    assert "is a file; give the path of a folder" in _one_line_error(capsys, rc)
    rc = main(["eval", "--checkpoint", str(BC), "--out", str(a_file)])
    assert "is a file; give the path of a folder" in _one_line_error(capsys, rc)
    rc = main(["eval", "--checkpoint", str(tmp_path)])
    assert f"checkpoint {tmp_path} is a folder" in _one_line_error(capsys, rc)
    run = tmp_path / "run"
    run.mkdir()
    shutil.copy(BC, run / "policy.safetensors")
    rc = main(["eval", "--checkpoint", str(run)])
    assert f"did you mean {run / 'policy.safetensors'}?" in _one_line_error(capsys, rc)
    rc = main(["eval", "--checkpoint", str(BC), "--num-workers", "-2"])
    assert "num_workers must be >= 0" in _one_line_error(capsys, rc)
    assert a_file.read_bytes() == DEMOS.read_bytes()


def test_export_overwrite_replaces_only_a_lerobot_dataset(tmp_path, capsys):
    mine = tmp_path / "my_run"
    mine.mkdir()
    (mine / "notes.txt").write_text("keep me")
    args = ["export", "--dataset", str(DEMOS), "--out", str(mine), "--overwrite"]
    rc = main(args)
    assert "is not a LeRobot dataset (no meta/info.json)" in _one_line_error(capsys, rc)
    assert (mine / "notes.txt").read_text() == "keep me"
    out = tmp_path / "lerobot"
    assert main(["export", "--dataset", str(DEMOS), "--out", str(out)]) == 0
    assert main(["export", "--dataset", str(DEMOS), "--out", str(out), "--overwrite"]) == 0


def test_collect_that_keeps_no_demo_of_a_task_fails_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "none.h5"
    args = ["collect", "--env", "metaworld/reach-v3", "--max-steps", "3", "--out", str(out)]
    rc = main([*args, "--episodes-per-task", "1", "--max-attempts-factor", "1"])
    last = capsys.readouterr().err.strip().splitlines()[-1]  # after collect's progress bar
    assert rc == 2 and "succeeded in none of its attempts on reach-v3" in last
    assert not out.exists()


def test_ctrl_c_is_one_line_that_says_how_to_resume(monkeypatch, capsys, tmp_path):
    def interrupted(cfg):
        raise KeyboardInterrupt

    commands = cli._commands()
    monkeypatch.setattr(
        cli, "_commands", lambda: {k: (c, interrupted, p) for k, (c, _, p) in commands.items()}
    )
    run = tmp_path / "run"
    rc = main(["finetune", "--init", str(BC), "--run.run-dir", str(run)])
    said = _one_line_error(capsys, rc, code=130)
    assert said == f"interrupted before the first checkpoint of {run}"
    (run / "checkpoints").mkdir(parents=True)
    shutil.copy(BC, run / "checkpoints" / "last_state.safetensors")
    rc = main(["finetune", "--init", str(BC), "--run.run-dir", str(run)])
    assert "keeps its last checkpoint: rerun with --run.resume" in _one_line_error(capsys, rc, 130)
    rc = main(["collect", "--env", "metaworld/reach-v3"])
    assert _one_line_error(capsys, rc, code=130) == "interrupted"


def test_a_ray_address_with_no_cluster_is_one_line(monkeypatch):
    import ray

    from chunkrl.core.errors import EnvError
    from chunkrl.envs.ray_backend import ensure_ray

    monkeypatch.setattr(ray, "is_initialized", lambda: False)
    # nothing listens on port 1: refused at once, before Ray's minute of retries
    with pytest.raises(EnvError, match="ray_address '127.0.0.1:1': no Ray cluster reachable"):
        ensure_ray("127.0.0.1:1")

    def no_cluster(**kwargs):  # an address Ray looks up itself
        raise ConnectionError("Could not find any running Ray instance")

    monkeypatch.setattr(ray, "init", no_cluster)
    with pytest.raises(EnvError, match="ray_address 'auto': no Ray cluster reachable"):
        ensure_ray("auto")


def test_eval_runs_a_checkpoint_the_way_its_run_evaluated_it(tmp_path):
    """A fine-tune executing k = 2 of each 4-action chunk records k; `chunkrl eval` takes it
    unless told otherwise (open loop over whole chunks would be another controller)."""
    import json

    ckpt = tmp_path / "run" / "policy.safetensors"
    save_policy(load_policy(BC), ckpt, extra={"executor": "open_loop", "n_exec": 2})
    args = ["--tasks", "reach-v3", "--episodes", "1", "--max-episode-steps", "12", "--no-progress"]
    assert main(["eval", "--checkpoint", str(ckpt), *args]) == 0
    assert main(["eval", "--checkpoint", str(ckpt), *args, "--n-exec", "4"]) == 0
    for folder, n in (("eval_open_loop_reach-v3_n2", 2), ("eval_open_loop_reach-v3", 4)):
        r = json.loads((ckpt.parent / folder / "results.json").read_text())
        assert r["meta"]["executor_kwargs"]["n_exec"] == n
        assert r["episodes"][0]["queries"] == 12 // n


def test_eval_reads_the_run_folder_of_a_checkpoint_written_before_the_record(tmp_path, capsys):
    """An older fine-tune's file records no executor: its run's config.json says k; and
    --n-exec always means open loop, refused beside an executor that is not."""
    import json

    run = tmp_path / "old_ppo"
    run.mkdir()
    shutil.copy(BC, run / "policy.safetensors")  # no executor in its extra
    (run / "config.json").write_text(
        json.dumps({"run": {"run_dir": str(run)}, "ppo": {"chunk": 3}})
    )
    args = ["--tasks", "reach-v3", "--episodes", "1", "--max-episode-steps", "12", "--no-progress"]
    assert main(["eval", "--checkpoint", str(run / "policy.safetensors"), *args]) == 0
    r = json.loads((run / "eval_open_loop_reach-v3_n3" / "results.json").read_text())
    assert r["episodes"][0]["queries"] == 4
    (run / "config.json").write_text('{"eval": null}')  # another tool's: no record there
    assert main(["eval", "--checkpoint", str(run / "policy.safetensors"), *args]) == 0
    r = json.loads((run / "eval_open_loop_reach-v3" / "results.json").read_text())
    assert r["episodes"][0]["queries"] == 3  # 12 steps of whole 4-action chunks
    rc = main(["eval", "--checkpoint", str(BC), "--executor", "closed_loop", "--n-exec", "2"])
    assert "--n-exec sets the open-loop executor; closed_loop runs" in _one_line_error(capsys, rc)


def test_a_run_without_a_progress_bar_logs_each_tenth(caplog):
    """`--run.no-progress` (output to a file, a cluster job): one log line per tenth of the
    run, with the bar's last postfix, from where a resumed run starts; none with the bar."""
    import logging

    from chunkrl.core.progress import ProgressBar

    caplog.set_level(logging.INFO, logger="chunkrl")
    bar = ProgressBar(total=1000, initial=250, desc="ppo k=4", disable=True, log_tenths=True)
    for i in range(25):
        bar.set_postfix(succ=f"{i / 100:.2f}")
        bar.update(30)  # 250 -> 1000
    bar.close()
    lines = [r.getMessage() for r in caplog.records]
    assert lines[0] == "ppo k=4: 310 / 1000 its, succ=0.01"  # 300 is the first tenth past 250
    assert len(lines) == 8 and lines[-1] == "ppo k=4: 1000 / 1000 its, succ=0.24"
    caplog.clear()
    with open(os.devnull, "w") as devnull:
        shown = ProgressBar(total=10, desc="x", disable=False, log_tenths=True, file=devnull)
        shown.update(10)
        shown.close()
    assert not caplog.records


def test_the_command_sets_openmps_wait_policy_before_torch_loads(monkeypatch):
    """`chunkrl` (entry.py) makes torch's idle threads sleep, not spin, unless the user chose;
    it must do so before torch is imported, or OpenMP never reads it."""
    import subprocess
    import sys

    import chunkrl.entry as entry

    code = "import sys, chunkrl.entry; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"
    monkeypatch.setattr(cli, "main", lambda: 0)
    monkeypatch.delenv("OMP_WAIT_POLICY", raising=False)
    assert entry.main() == 0 and os.environ["OMP_WAIT_POLICY"] == "PASSIVE"
    monkeypatch.setenv("OMP_WAIT_POLICY", "ACTIVE")
    entry.main()
    assert os.environ["OMP_WAIT_POLICY"] == "ACTIVE"
