"""`chunkrl report`: a self-contained HTML page of a run folder, and the page checker."""

import base64
import copy
import importlib.util
import io
import json
import re
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from chunkrl.cli import main
from chunkrl.core import CheckpointError, atomic_write_json
from chunkrl.eval import EpisodeResult, write_report
from chunkrl.eval.html_report import build_html_report, pick_tb_tags, write_html_report
from chunkrl.eval.report import eval_point

CHECKER = Path(__file__).parents[1] / "benchmarks" / "report_screenshot.py"
TASKS = ("reach-v3", "push-v3")


def _load_checker():
    spec = importlib.util.spec_from_file_location("report_screenshot", CHECKER)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _episodes(successes: dict[str, list[bool]], frames: bool = False) -> list[EpisodeResult]:
    """Episode k of a task lasts 40 + 10 k steps; with `frames`, episode 0 carries a video."""
    rng = np.random.default_rng(0)
    out = []
    for task, ok in successes.items():
        for k, s in enumerate(ok):
            r = EpisodeResult(task, 1_000_000 + k, s, 10.0 * s, 40 + 10 * k, 10, 0.1, score=s)
            if frames and k == 0:
                r.frames = [rng.integers(0, 255, (32, 48, 3), dtype=np.uint8) for _ in range(6)]
            out.append(r)
    return out


@pytest.fixture(scope="module")
def ppo_run(tmp_path_factory) -> Path:
    """A tiny PPO run folder written by the real writers: config, curve, eval, tb/, video."""
    from torch.utils.tensorboard import SummaryWriter

    from chunkrl.algos import PPO_PRESETS

    run = tmp_path_factory.mktemp("ppo_run")
    cfg = copy.deepcopy(PPO_PRESETS["mt10-500k"])
    atomic_write_json(run / "config.json", json.loads(json.dumps(asdict(cfg), default=str)))
    first = _episodes({"reach-v3": [True, False], "push-v3": [False, False]})
    curve = {
        "train": [[1000 * i, i / 10] for i in range(1, 11)],
        "eval": [eval_point(first, 0), eval_point(_episodes({t: [True] * 2 for t in TASKS}), 9000)],
    }
    atomic_write_json(run / "learning_curve.json", curve)
    final = {"reach-v3": [True, True, True, False], "push-v3": [True, False, False, False]}
    meta = {"title": "tiny PPO run", "checkpoint": str(run / "policy.safetensors")}
    write_report(_episodes(final, frames=True), run / "eval", meta)  # + one MP4 per task
    write_report(_episodes({"reach-v3": [True]}), run / "eval_closed_loop", {"title": "closed"})
    with SummaryWriter(str(run / "tb")) as tb:
        for step in range(0, 9000, 1000):
            for tag in ("loss/policy", "loss/value", "ppo/approx_kl", "perf/rollout_steps_per_s"):
                tb.add_scalar(tag, 1.0 + step / 1000, step)
            tb.add_scalar("task_envs/reach-v3", 2, step)
    return run


def _first_png_payload(page: str) -> str:
    return re.search(r'src="data:image/png;base64,([^"]*)"', page).group(1)


def _srcs(page: str) -> list[str]:
    return re.findall(r'\b(?:src|href)="([^"]*)"', page)


def test_report_page_is_self_contained_and_shows_the_run(ppo_run):
    from PIL import Image

    page = build_html_report(ppo_run)
    refs = _srcs(page)
    assert refs and not [r for r in refs if not r.startswith("data:")]
    assert "http" not in " ".join(r[:40] for r in refs)
    assert "<link" not in page and "<script" not in page
    pngs = [r for r in refs if r.startswith("data:image/png;base64,")]
    assert len(pngs) >= 4  # success bars, success curve, per-task curves, TensorBoard grid
    for uri in pngs:
        Image.open(io.BytesIO(base64.b64decode(uri.split(",", 1)[1], validate=True))).verify()
    videos = [r for r in refs if r.startswith("data:video/mp4;base64,")]
    assert len(videos) == 2
    for uri in videos:
        assert base64.b64decode(uri.split(",", 1)[1], validate=True)[4:8] == b"ftyp"
    # the header and the final table: reach 3/4, push 1/4, mean 0.5 over 8 episodes
    assert "<h1>tiny PPO run</h1>" in page and "chunked PPO + self-BC" in page
    for text in ("reach-v3", "push-v3", ">0.750<", ">0.250<", ">0.500<", ">8<", ">55.0<"):
        assert text in page, text
    assert "score" not in page.split("Final evaluation")[1].split("</table>")[0]  # = success
    assert "The mean row's success (and stage 4) averages the tasks" in page  # 2 tasks
    assert "eval_closed_loop" in page  # the other evaluation's row
    assert "loss/value" in page and "task_envs/reach-v3" not in page.split("Configuration")[0]
    assert "<details open><summary>config.json</summary>" in page
    assert "&quot;actor_lr&quot;: 0.0001" in page  # the config, escaped inside <pre>


def test_report_omits_what_a_folder_lacks(ppo_run, tmp_path):
    eval_only = build_html_report(ppo_run / "eval")  # results.json at the top
    assert "Final evaluation" in eval_only and "Learning curves" not in eval_only
    assert "TensorBoard" not in eval_only and "Evaluation videos" in eval_only
    bc = tmp_path / "bc"
    atomic_write_json(
        bc / "learning_curve.json", {"train": [], "eval": [], "loss": [[1, 2.0], [2, 1.0]]}
    )
    page = build_html_report(bc)
    assert "BC loss" in page and "Final evaluation" not in page and "Configuration" not in page


def test_pick_tb_tags_prefers_losses_and_caps():
    tags = ["task_envs/a", "train/success", "perf/x", "loss/b", "ppo/clipfrac", "loss/a"]
    assert pick_tb_tags(tags) == ["loss/b", "loss/a", "ppo/clipfrac", "perf/x"]
    assert pick_tb_tags(tags, cap=2) == ["loss/b", "loss/a"]
    assert pick_tb_tags(["loss/a", "train/episode_return"], cap=1) == ["train/episode_return"]
    assert pick_tb_tags(["task_envs/a", "custom/q"]) == ["custom/q"]


def test_checker_passes_a_good_page_and_names_broken_references(ppo_run, tmp_path):
    good = write_html_report(ppo_run, tmp_path / "good.html")
    r = subprocess.run(
        [sys.executable, str(CHECKER), str(good), "--check-only"], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    page = good.read_text()
    png = "data:image/png;base64,"
    broken = {
        "bad_magic": page.replace(png, png + base64.b64encode(b"notapng!").decode(), 1),
        "bad_base64": page.replace(png, png + "@@@", 1),
        "missing_file": page.replace("<h1>", '<img src="missing.png" alt="x"><h1>', 1),
        "remote": page.replace("<h1>", '<img src="https://cdn.example/x.png"><h1>', 1),
        "not_data": page.replace('src="data:video/mp4;', 'src="data:video/mp4,', 1),
    }
    checker = _load_checker()
    for name, text in broken.items():
        path = tmp_path / f"{name}.html"
        path.write_text(text)
        problems = checker.check_page(path)
        assert len(problems) == 1 and str(path) in problems[0], (name, problems)
    r = subprocess.run(
        [sys.executable, str(CHECKER), str(tmp_path / "missing_file.html"), "--check-only"],
        capture_output=True,
        text=True,
    )
    assert r.returncode == 1 and "missing.png does not exist" in r.stderr
    (tmp_path / "here.png").write_bytes(base64.b64decode(_first_png_payload(page)))
    rel = tmp_path / "relative.html"
    rel.write_text(page.replace("<h1>", '<img src="here.png" alt="x"><h1>', 1))
    assert checker.check_page(rel) == []


def test_cli_report_writes_the_page(ppo_run, tmp_path, capsys):
    assert main(["report", str(ppo_run)]) == 0
    assert (ppo_run / "report.html").exists() and "report.html" in capsys.readouterr().out
    out = tmp_path / "sub" / "r.html"
    assert main(["report", str(ppo_run / "eval"), "--out", str(out)]) == 0
    assert "Final evaluation" in out.read_text()
    capsys.readouterr()
    assert main(["report", str(ppo_run), "--out", str(tmp_path)]) == 2  # a folder, not a file
    err = capsys.readouterr().err.strip()
    assert err == f"error: out {tmp_path} is a folder; give the path of a file to write"


def test_cli_report_of_a_non_run_folder_is_one_line(tmp_path, capsys):
    (tmp_path / "notes.txt").write_text("x")
    cases = [(tmp_path, "is not a run folder"), (tmp_path / "nope", "does not exist")]
    notes = tmp_path / "notes.txt"  # the folder's error, not --out's: no --out was given
    cases.append((notes, f"error: run folder {notes} is a file, not a folder"))
    for folder, says in cases:
        assert main(["report", str(folder)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.startswith("error: ") and "\n" not in err and str(folder) in err and says in err
    with pytest.raises(CheckpointError, match=r"config.json is missing or not valid JSON"):
        (tmp_path / "config.json").write_text("{")
        build_html_report(tmp_path)
    (tmp_path / "config.json").write_text("{}")
    (tmp_path / "learning_curve.json").write_text("[1, 2]")
    with pytest.raises(CheckpointError, match=r"learning_curve.json is not a JSON object$"):
        build_html_report(tmp_path)
    (tmp_path / "learning_curve.json").unlink()
    task = {"episodes": 2, "success_ci95": [0, 1]}  # no success: hand-edited, or older
    for folder in (tmp_path, tmp_path / "eval_sg"):  # the final evaluation, another one
        folder.mkdir(exist_ok=True)
        summary = {"tasks": {"a": task}, "mean": task}
        (folder / "results.json").write_text(json.dumps({"summary": summary}))
        with pytest.raises(
            CheckpointError, match=r"results.json is incomplete or corrupt .*'success'"
        ):
            build_html_report(tmp_path)
        (folder / "results.json").unlink()


def test_evaluation_summary_counts_episodes_a_physics_error_cut_off(tmp_path, caplog):
    results = _episodes({"insertion": [True, False, False]})
    results[2].physics_error = True
    summary = write_report(results, tmp_path / "eval", {"title": "t"})["summary"]
    assert summary["mean"]["physics_errors"] == 1
    episodes = json.loads((tmp_path / "eval" / "results.json").read_text())["episodes"]
    assert [e["physics_error"] for e in episodes] == [False, False, True]
    assert "1 evaluation episodes were cut off by a physics error" in caplog.text


def test_results_md_has_a_score_column_only_where_episodes_are_graded(tmp_path):
    from chunkrl.eval import markdown_table, summarize_results

    binary = summarize_results(_episodes({"reach-v3": [True, False]}))
    assert "score" not in markdown_table(binary) and "mean row" not in markdown_table(binary)
    two = markdown_table(summarize_results(_episodes({"a": [True], "b": [False, False]})))
    assert two.splitlines()[-1].startswith("The mean row's success averages the tasks")
    graded = _episodes({"pusht": [True, False]})
    graded[1].score = 0.5  # Push-T: the best coverage over 0.95, short of success
    table = markdown_table(summarize_results(graded))
    assert "| 95 % CI | score | return |" in table
    assert "| pusht | 2 | 0.500 | " in table and "| 0.750 | 5.0 |" in table
    zero = _episodes({"pusht": [False, False]})  # no coverage at all: score = success = 0
    write_report(zero, tmp_path / "eval", {"title": "t", "env": "pusht/pusht"})
    assert "| 95 % CI | score | return |" in (tmp_path / "eval/results.md").read_text()
    from chunkrl.eval.html_report import results_table

    page = results_table(json.loads((tmp_path / "eval/results.json").read_text()))
    assert "<th>score</th>" in page  # the suite's own metric, shown where it equals success


def test_results_json_of_an_evaluation_without_successes_is_strict_json(tmp_path):
    write_report(_episodes({"reach-v3": [False, False]}), tmp_path / "eval", {"title": "t"})
    text = (tmp_path / "eval" / "results.json").read_text()

    def refuse(constant):
        raise ValueError(f"{constant} is not JSON")

    mean = json.loads(text, parse_constant=refuse)["summary"]["mean"]
    assert mean["success"] == 0.0 and mean["length_success"] is None
    assert "| — |" in (tmp_path / "eval" / "results.md").read_text()


def test_results_md_shows_the_compute_per_control_step(tmp_path):
    from chunkrl.eval import markdown_table, summarize_results

    episodes = _episodes({"pusht": [True, False]})  # 40 + 50 control steps
    for r, evaluations, seconds in zip(episodes, (1200, 1500), (0.09, 0.0)):
        r.evaluations, r.policy_seconds = evaluations, seconds
    table = markdown_table(summarize_results(episodes))
    assert "| evaluations / step | policy ms / env step (batched) |" in table.splitlines()[0]
    assert table.splitlines()[2].endswith("| 30.00 | 1.00 |")  # 2700 / 90, 90 ms / 90
    no_count = markdown_table(summarize_results(_episodes({"reach-v3": [True]})))
    assert no_count.splitlines()[2].endswith("| — | 0.00 |")
