"""`chunkrl collect | train | finetune | eval | export | envs | report`: typed configs, tyro.

Every user-facing error is a `ChunkRLError`: printed as one line, exit status 2.
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import io
import logging
import math
import os
import re
import sys
import typing
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Annotated, Literal

import tyro

from chunkrl.core.errors import ChunkRLError, ConfigError, EnvError, WorkerDiedError
from chunkrl.core.validation import as_paths, check_output_dir, require_at_least
from chunkrl.steering.methods import SteeringConfig, parse_methods

# each steering setting, and the method that reads it
STEERING_SETTINGS = {
    "sg_weight": "sg",
    "ac_tau": "ac",
    "ema_lambda": "ema",
    "bid_samples": "bid",
    "bid_rho": "bid",
    "bid_modes": "bid",
}

log = logging.getLogger("chunkrl")


@dataclass
class EvalConfig(SteeringConfig):
    """`chunkrl eval`: roll out a checkpoint over fixed evaluation seeds."""

    checkpoint: Path | None = None
    """A policy .safetensors file (e.g. runs/bc/policy.safetensors)."""
    expert: bool = False
    """Evaluate the scripted expert instead of a checkpoint (needs --env and --out)."""
    expert_fixes: bool = True
    """With --expert: correct the shipped scripts' known flaws (as `collect` does)."""
    env: str | None = None
    """Env to evaluate on (default: the env the policy was trained on)."""
    episodes: int = 50
    """Episodes per task."""
    tasks: tuple[str, ...] = ()
    """Subset of the suite's tasks (default: all)."""
    executor: Literal["open_loop", "closed_loop", "temporal_ensemble"] | None = None
    """How chunks run when --steer picks no executor (ac, ema and bid pick their own);
    default: the way the checkpoint's own run evaluated it (else open_loop)."""
    n_exec: int | None = None
    """Open loop: actions run per chunk (default: the run's, e.g. a fine-tune's k; else h)."""
    ensemble_m: float = 0.01
    """Temporal ensembling weight decay m."""
    envs_per_task: int = 2
    """Envs per task. A run's own evaluations use 1 (and one torch thread): with 2 the
    policy's batches differ, and so can the last bits of its actions. A diffusion policy draws
    its noise for the whole batch, so its episodes also depend on which envs share a batch
    (--envs-per-task, --episodes, --tasks): compare its evaluations at the same settings."""
    num_workers: int = 2
    backend: Literal["process", "ray"] = "process"
    """Env workers: processes on this machine, or Ray actors (docs/ray.md)."""
    ray_address: str | None = None
    """With --backend ray: an existing cluster ("auto", "head:6379"); None starts Ray here."""
    max_episode_steps: int | None = None
    perturb: float = 0.0
    """Push the env's object by (P, P) a step (Push-T: pixels; BID's stochastic setting)."""
    sampler: Literal["ddim", "ddpm"] | None = None
    """Diffusion policies: override the checkpoint's sampler ..."""
    sample_steps: int | None = None
    """... and its number of denoising steps."""
    bid_weak: Path | None = None
    """--steer bid: the weaker checkpoint forward contrast pushes away from."""
    video: int = 0
    """Write MP4s of the first K episodes of each task."""
    overwrite: bool = False
    """Replace an earlier evaluation in the output folder (its results and videos)."""
    out: Path | None = None
    """Output folder (default: eval_<method>[_<what differs>] in the checkpoint's run folder,
    e.g. eval_sg_ac_w0.5_P1: one folder per checkpoint, env, tasks, n_exec, steering setting
    other than its default, perturbation and sampler)."""
    progress: bool = True

    def validate(self) -> None:
        as_paths(self, ("checkpoint", "bid_weak", "out"))
        if self.episodes < 1:
            raise ConfigError(f"episodes must be >= 1, got {self.episodes}")
        if self.video < 0:
            raise ConfigError(f"video must be >= 0, got {self.video}")
        require_at_least(self, ("envs_per_task",))
        self._validate_numbers()
        if len(set(self.tasks)) != len(self.tasks):
            raise ConfigError(f"--tasks names a task twice: {' '.join(self.tasks)}")
        for name in ("n_exec", "max_episode_steps", "sample_steps"):
            if getattr(self, name) is not None:
                require_at_least(self, (name,))
        if self.expert == (self.checkpoint is not None):
            raise ConfigError("give either --checkpoint or --expert")
        if self.expert and (self.env is None or self.out is None):
            raise ConfigError("--expert needs --env and --out")
        if not self.expert and not self.expert_fixes:
            raise ConfigError("--no-expert-fixes is used only with --expert")
        if "bid" in self.steer and self.bid_weak is None:
            raise ConfigError("--steer bid needs --bid-weak (an earlier, weaker checkpoint)")
        if self.bid_weak is not None and "bid" not in self.steer:
            raise ConfigError("--bid-weak is used only with --steer bid")
        self._refuse_unused_steering()
        require_at_least(self, ("num_workers",), minimum=0)
        if self.ray_address is not None and self.backend != "ray":
            raise ConfigError("--ray-address is used only with --backend ray")
        if self.out is not None:
            check_output_dir(self.out)

    def _refuse_unused_steering(self) -> None:
        """A steering setting given without its method would be ignored without a word."""
        methods = parse_methods(self.steer)
        defaults = SteeringConfig()
        for name, method in STEERING_SETTINGS.items():
            value = getattr(self, name)
            if value != getattr(defaults, name) and method not in methods:
                flag = "--" + name.replace("_", "-")
                raise ConfigError(
                    f"{flag} {value} is used only with --steer {method} (or a combination "
                    f"with it, e.g. sg+ac); add it to --steer, or leave {flag} out"
                )

    def _validate_numbers(self) -> None:
        """The steering settings as flags (a NaN weight used to reach the simulator as NaN
        actions, scored as a plain failure)."""
        checks = [
            ("--sg-weight", self.sg_weight, self.sg_weight >= 0, ">= 0"),
            ("--ac-tau", self.ac_tau, -1 <= self.ac_tau <= 1, "in [-1, 1]"),
            ("--ema-lambda", self.ema_lambda, 0 < self.ema_lambda <= 1, "in (0, 1]"),
            ("--ensemble-m", self.ensemble_m, True, ""),
            ("--bid-rho", self.bid_rho, self.bid_rho >= 0, ">= 0"),
            ("--perturb", self.perturb, True, "(negative: pushed along -x, -y)"),
        ]
        for flag, value, ok, want in checks:
            if not (math.isfinite(value) and ok):
                want = f" {want}" if want else ""
                raise ConfigError(f"{flag} must be a finite number{want}, got {value}")
        require_at_least(self, ("bid_samples",), minimum=2)
        if "bid" in self.steer and not 1 <= self.bid_modes <= self.bid_samples // 2:
            raise ConfigError(
                f"--bid-modes must be in [1, --bid-samples // 2 = {self.bid_samples // 2}], "
                f"got {self.bid_modes}"
            )


def _recorded_eval(cfg: EvalConfig) -> dict:
    """How the checkpoint's run evaluated it: the policy file's record (`executor`,
    `n_exec`), else, for files written before it, what the run folder's config.json says."""
    from chunkrl.core.io import read_json, read_tensor_meta

    if cfg.expert:
        return {}
    extra = read_tensor_meta(cfg.checkpoint).get("extra")
    if isinstance(extra, dict) and "executor" in extra:
        return extra
    saved_path = _run_folder(cfg.checkpoint) / "config.json"
    try:
        saved = read_json(saved_path) if saved_path.exists() else {}
    except ChunkRLError:
        return {}
    if not isinstance(saved, dict):
        return {}  # another tool's config.json
    if isinstance(saved.get("ppo"), dict):  # a fine-tune: open loop, k a chunk
        return {"executor": "open_loop", "n_exec": saved["ppo"].get("chunk")}
    evaluation = saved.get("eval")
    if isinstance(evaluation, dict) and isinstance(evaluation.get("executor"), str):
        return {"executor": evaluation["executor"]}
    return {}


def _executor_settings(cfg: EvalConfig, steering, recorded: dict) -> tuple[str, dict]:
    """The executor and its settings: --steer's, else --executor (--n-exec: open loop),
    else what the checkpoint's run evaluated with (a fine-tune's k), else whole chunks open
    loop."""
    if steering.executor and cfg.executor and cfg.executor != steering.executor:
        raise ConfigError(
            f"--executor {cfg.executor}: --steer {cfg.steer} runs the {steering.executor} "
            "executor; drop one"
        )
    executor = steering.executor or cfg.executor
    if cfg.n_exec is not None:
        if executor not in (None, "open_loop"):
            raise ConfigError(f"--n-exec sets the open-loop executor; {executor} runs instead")
        executor = "open_loop"
    executor = executor or recorded.get("executor") or "open_loop"
    kwargs = dict(steering.executor_kwargs)
    if executor == "open_loop":
        same = recorded.get("executor") == "open_loop"
        kwargs["n_exec"] = cfg.n_exec or (recorded.get("n_exec") if same else None)
    elif executor == "temporal_ensemble":
        kwargs["m"] = cfg.ensemble_m
    if executor != "temporal_ensemble" and cfg.ensemble_m != EvalConfig.ensemble_m:
        raise ConfigError(
            f"--ensemble-m {cfg.ensemble_m} is used only by --executor temporal_ensemble; "
            f"{executor} runs instead"
        )
    return executor, kwargs


def _run_folder(ckpt: Path) -> Path:
    return ckpt.parent.parent if ckpt.parent.name == "checkpoints" else ckpt.parent


def _eval_folder(
    cfg: EvalConfig, policy, trained_on: str, executor: str, kwargs: dict, steered: bool
) -> Path:
    """--out, or in the checkpoint's run folder eval_<method>, then what sets this
    evaluation apart: a steering setting other than its default, another checkpoint of the
    run, another env than the policy's, a task subset, k other than the chunk, a perturbation,
    a sampler. `steered`: --steer picked the executor (ac, ema, bid), so its name says it."""
    from chunkrl.envs import get_suite

    if cfg.out is not None:
        return cfg.out
    ckpt, env = cfg.checkpoint, cfg.env or trained_on
    # a steer that picks no executor (sg) is named with the executor it runs on
    parts = [cfg.steer.replace("+", "_")] if cfg.steer else []
    if not steered:
        parts.append(executor)
    parts += _non_default_settings(cfg, executor)
    if ckpt.name != "policy.safetensors":  # e.g. checkpoints/policy_<step>
        parts.append(ckpt.stem)
    if env != trained_on:
        parts.append(env.replace("/", "-"))
    tasks = sorted(set(cfg.tasks))
    if tasks and tasks != sorted(get_suite(env).tasks):
        name = "+".join(tasks)
        parts.append(name if len(name) <= 60 else f"{len(tasks)}tasks-{_digest(name)}")
    if kwargs.get("n_exec") not in (None, policy.chunk_size):
        parts.append(f"n{kwargs['n_exec']}")
    if cfg.perturb:
        parts.append(f"P{cfg.perturb:.15g}")
    if cfg.sampler or cfg.sample_steps:
        parts.append(f"{cfg.sampler or ''}{cfg.sample_steps or ''}")
    return _run_folder(ckpt) / f"eval_{'_'.join(parts)}"


_NAMED_SETTINGS = {  # a method or executor -> its settings, by the letters a folder names them
    "sg": (("sg_weight", "w"),),
    "ac": (("ac_tau", "tau"),),
    "ema": (("ema_lambda", "lam"),),
    "bid": (("bid_samples", "N"), ("bid_rho", "rho"), ("bid_modes", "modes")),
    "temporal_ensemble": (("ensemble_m", "m"),),
}


def _non_default_settings(cfg: EvalConfig, executor: str) -> list[str]:
    """The settings of the methods in use that differ from their defaults (e.g. w0.5 for
    --steer sg --sg-weight 0.5), so that a sweep's evaluations land in folders of their own."""
    from chunkrl.steering.methods import parse_methods

    defaults = {f.name: f.default for f in fields(EvalConfig)}
    parts = []
    for method in dict.fromkeys((*parse_methods(cfg.steer), executor)):  # ema: both
        for name, letters in _NAMED_SETTINGS.get(method, ()):
            value = getattr(cfg, name)
            if value != defaults[name]:
                parts.append(f"{letters}{value:.15g}")  # 0.9999999 is not 1
    return parts


def _digest(text: str) -> str:
    import hashlib

    return hashlib.sha1(text.encode()).hexdigest()[:8]


def _check_recorded_env(checkpoint: Path, env: str) -> None:
    """The env a checkpoint names exists here (a plugin's env needs its CHUNKRL_PLUGINS)."""
    from chunkrl.envs import get_suite

    try:
        get_suite(env)
    except EnvError as e:
        raise EnvError(f"{checkpoint} was trained on {env}, not an env here: {e}") from None


def run_eval(cfg: EvalConfig) -> dict:
    from chunkrl.eval import evaluate, write_report
    from chunkrl.experts import ScriptedPolicy
    from chunkrl.policies import load_policy
    from chunkrl.steering import BIDSource
    from chunkrl.steering.methods import SteeringPlan, apply_sampling, plan_steering

    cfg.validate()
    policy = (
        ScriptedPolicy(cfg.env, cfg.expert_fixes) if cfg.expert else load_policy(cfg.checkpoint)
    )
    cfg = _with_checkpoint_guidance(cfg, policy)
    env = cfg.env or policy.config.env
    if not cfg.env:
        _check_recorded_env(cfg.checkpoint, env)
    trained_on = getattr(policy.config, "env", "")
    steering = plan_steering(cfg)
    executor, kwargs = _executor_settings(cfg, steering, _recorded_eval(cfg))
    out = _eval_folder(cfg, policy, trained_on, executor, kwargs, steering.executor is not None)
    check_output_dir(out)
    _check_eval_folder(out, cfg.overwrite)
    if not cfg.expert and trained_on and env != trained_on:  # allowed: zero-shot rows do it
        log.warning("%s was trained on %s; evaluating it on %s", cfg.checkpoint, trained_on, env)
    if cfg.sampler or cfg.sample_steps:
        apply_sampling(
            policy,
            SteeringPlan(None, sampling={"sampler": cfg.sampler, "sample_steps": cfg.sample_steps}),
            asked_by="--sampler / --sample-steps",
        )
    apply_sampling(policy, steering)
    source = None
    if steering.bid:
        weak = load_policy(cfg.bid_weak).eval()
        apply_sampling(
            weak,
            SteeringPlan(None, sampling=dict(getattr(policy, "sampling", {}), sg_weight=0.0)),
            asked_by="--steer bid (--bid-weak)",
        )
        source = BIDSource(policy, weak, cfg.bid_samples, cfg.bid_rho, cfg.bid_modes)
    results = evaluate(
        policy,
        env,
        cfg.episodes,
        tasks=list(cfg.tasks) or None,
        executor=executor,
        executor_kwargs=kwargs,
        perturb=cfg.perturb,
        chunk_source=source,
        envs_per_task=cfg.envs_per_task,
        num_workers=cfg.num_workers,
        backend=cfg.backend,
        ray_address=cfg.ray_address,
        max_episode_steps=cfg.max_episode_steps,
        video_episodes=cfg.video,
        progress=cfg.progress,
    )
    _clear_eval_folder(out)  # only now: an evaluation that fails leaves the earlier one
    return write_report(results, out, _eval_meta(cfg, policy, env, executor, kwargs))


def _with_checkpoint_guidance(cfg: EvalConfig, policy) -> EvalConfig:
    """A diffusion policy trained with a self-guidance weight samples with it unless --steer
    says sg: such an evaluation is an sg one, at the checkpoint's weight, and is named and
    recorded so (it was labelled as the bare executor)."""
    weight = float((getattr(policy, "sampling", None) or {}).get("sg_weight", 0.0))
    methods = parse_methods(cfg.steer)
    if weight <= 0 or "sg" in methods:
        return cfg
    log.info("%s samples with self-guidance w = %g (its own setting)", cfg.checkpoint, weight)
    return replace(cfg, steer="+".join(["sg", *methods]), sg_weight=weight)


def _check_eval_folder(out: Path, overwrite: bool) -> None:
    """An earlier evaluation in `out` is replaced only with --overwrite."""
    if (out / "results.json").exists() and not overwrite:
        raise ConfigError(
            f"{out} holds an evaluation (results.json); pass --overwrite to replace it, "
            "or --out another folder"
        )


def _clear_eval_folder(out: Path) -> None:
    """An earlier evaluation's files (--overwrite), so that no video of an episode the new one
    did not run is left beside its results."""
    if not (out / "results.json").exists():
        return
    for name in ("results.json", "results.md", "success.png"):
        (out / name).unlink(missing_ok=True)
    for video in (out / "videos").glob("*.mp4"):
        video.unlink()


def _eval_meta(cfg: EvalConfig, policy, env: str, executor: str, kwargs: dict) -> dict:
    """What results.json records of how the evaluation ran."""
    from chunkrl.core import EVAL_SEED_BASE
    from chunkrl.envs import get_suite

    method = cfg.steer or executor
    bid = {"weak": str(cfg.bid_weak), "samples": cfg.bid_samples}
    bid |= {"rho": cfg.bid_rho, "modes": cfg.bid_modes}
    return {
        "title": f"{'scripted expert' if cfg.expert else cfg.checkpoint} on {env} ({method})",
        "checkpoint": str(cfg.checkpoint),
        "env": env,
        "tasks": list(cfg.tasks) or list(get_suite(env).tasks),
        "executor": executor,
        "executor_kwargs": {**kwargs, "n_exec": kwargs.get("n_exec") or policy.chunk_size}
        if executor == "open_loop"
        else kwargs,
        "steer": cfg.steer,
        "sampling": getattr(policy, "sampling", None),
        "bid": bid if "bid" in cfg.steer else None,
        "perturb": cfg.perturb,
        "episodes_per_task": cfg.episodes,
        "max_episode_steps": cfg.max_episode_steps or get_suite(env).max_episode_steps,
        "envs_per_task": min(cfg.envs_per_task, cfg.episodes),  # as evaluate() builds them
        "seed_base": EVAL_SEED_BASE,
        "video_episodes": cfg.video,
    }


@dataclass
class EnvsConfig:
    """`chunkrl envs`: list env names."""


@dataclass
class ReportConfig:
    """`chunkrl report`: one self-contained HTML page (tables, plots, videos, config) of a run."""

    run_dir: tyro.conf.Positional[Annotated[Path, tyro.conf.arg(metavar="RUN_DIR")]]
    """A run folder (runs/ppo) or an evaluation folder (runs/ppo/eval_open_loop)."""
    out: Path | None = None
    """The HTML file to write (default RUN_DIR/report.html)."""


def _cmd_collect(cfg):
    from chunkrl.data.collect import collect_demos

    try:
        s = collect_demos(cfg)
    except WorkerDiedError as e:  # the demos saved so far are kept: say how to go on
        raise WorkerDiedError(f"{e}{_resume_hint(cfg)}") from None
    for task, v in s["per_task"].items():
        print(
            f"{task:28s} kept {v['kept']:3d}/{v['attempts']:3d} attempts  "
            f"expert success {v['expert_success']:.2f}  mean length {v['mean_length']}"
        )
    print(f"expert success {s['expert_success']:.3f}; wrote {s['episodes']} episodes to {s['out']}")


def _cmd_train(cfg):
    from chunkrl.algos import train_bc

    r = train_bc(cfg)
    if "halted_at" in r:
        print(f"halted at update {r['halted_at']}; continue with --run.resume")
        return
    _print_report(r.get("report"))
    print(f"policy: {r['policy']}\nrun folder: {r['run_dir']}")


def _cmd_finetune(cfg):
    from chunkrl.algos import finetune

    try:
        r = finetune(cfg)
    except WorkerDiedError as e:  # the last checkpoint is intact: say how to go on
        raise WorkerDiedError(
            f"{e}; the run stopped — continue it from its last checkpoint with the same flags "
            f"plus --run.resume (run folder {cfg.run.run_dir})"
        ) from None
    if "halted_at" in r:
        print(f"halted at iteration {r['halted_at']}; continue with --run.resume")
        return
    _print_report(r.get("report"))
    if r.get("rollout_over_sim_time") is not None:
        print(
            f"rollout throughput: {r['rollout_over_sim_time']:.2f} x the simulator's own pace "
            "(median over iterations; 1.00 = nothing but the simulator costs time)"
        )
    print(f"policy: {r['policy']}\nrun folder: {r['run_dir']} (learning_curve.png, tb/)")


def _cmd_eval(cfg):
    _print_report(run_eval(cfg))


def _cmd_envs(cfg):
    from chunkrl.envs import valid_env_names

    print("\n".join(valid_env_names()))


def _cmd_report(cfg):
    from chunkrl.eval.html_report import write_html_report

    print(f"report: {write_html_report(cfg.run_dir, cfg.out)}")


def _cmd_export(cfg):
    from chunkrl.data.lerobot import export_dataset

    r = export_dataset(cfg)
    print(f"wrote {r['episodes']} episodes ({r['frames']} frames) as {r['format']} to {r['out']}")


def _print_report(report):
    if not report:
        return
    print(report["table"])
    print(f"results: {report['dir']}/results.json  plot: {report['plot']}")
    for v in report["videos"][:3]:
        print(f"video: {v}")


def _commands():
    from chunkrl.algos import BC_PRESETS, PPO_PRESETS, BCConfig, PPOConfig
    from chunkrl.data.collect import CollectConfig
    from chunkrl.data.lerobot import ExportConfig

    # name -> (config class, function, presets)
    return {
        "collect": (CollectConfig, _cmd_collect, {}),
        "train": (BCConfig, _cmd_train, BC_PRESETS),
        "finetune": (PPOConfig, _cmd_finetune, PPO_PRESETS),
        "eval": (EvalConfig, _cmd_eval, {}),
        "envs": (EnvsConfig, _cmd_envs, {}),
        "export": (ExportConfig, _cmd_export, {}),
        "report": (ReportConfig, _cmd_report, {}),
    }


def _pop_preset(args: list[str]) -> tuple[str | None, list[str]]:
    """`--preset NAME` (or `--preset=NAME`) out of `args`."""
    for i, a in enumerate(args):
        if a == "--preset":
            if i + 1 >= len(args):
                raise ConfigError("--preset needs a name")
            return args[i + 1], args[:i] + args[i + 2 :]
        if a.startswith("--preset="):
            return a.split("=", 1)[1], args[:i] + args[i + 1 :]
    return None, args


def _path_flags(cls, prefix: str = "--") -> set[str]:
    """The flags of `cls`'s Path fields (nested configs included), spelled as tyro spells them."""
    out: set[str] = set()
    for name, hint in typing.get_type_hints(cls).items():
        flag = prefix + name.replace("_", "-")
        kinds = typing.get_args(hint) or (hint,)
        if Path in kinds:
            out.add(flag)
        elif dataclasses.is_dataclass(hint):
            out |= _path_flags(hint, flag + ".")
    return out


def _refuse_empty_paths(cls, args: list[str]) -> None:
    """`--out ""` would parse as the path "." (the current folder): a path is never empty."""
    paths = _path_flags(cls)
    for i, a in enumerate(args):
        flag, _, value = a.partition("=") if a.startswith("--") and "=" in a else ("", "", "")
        if not flag and a == "" and i > 0 and args[i - 1].startswith("--"):
            flag, value = args[i - 1], a
        elif not flag and a == "":  # a positional path (report's RUN_DIR)
            raise ConfigError(
                "an empty argument is given (as a path it would be the current folder)"
            )
        if flag.replace("_", "-") in paths and value == "":
            raise ConfigError(f"{flag} is given an empty path; give one, or leave the flag out")


def _parse(name: str, cls, presets: dict, args: list[str]):
    """The command's config: a preset (default: the defaults) with the flags applied on top."""
    _refuse_empty_paths(cls, args)
    preset, args = _pop_preset(args)
    default = None
    if preset is not None:
        if preset not in presets:
            valid = ", ".join(presets) or "none for this command"
            raise ConfigError(f"unknown preset {preset!r} for `chunkrl {name}`; valid: {valid}")
        default = copy.deepcopy(presets[preset])
    doc = (cls.__doc__ or "").strip()
    if presets:
        doc += f"\n\nPresets (--preset NAME, then any flag on top): {', '.join(presets)}."
    captured = io.StringIO()
    # an error box unwrapped, so long values stay whole (help keeps the terminal's width)
    wide = {} if {"-h", "--help"} & set(args) else {"COLUMNS": "100000"}
    try:
        with contextlib.redirect_stderr(captured), _environ(wide):
            return tyro.cli(
                cls, args=args, prog=f"chunkrl {name}", default=default, description=doc
            )
    except SystemExit as e:
        if e.code in (0, None):  # --help
            sys.stderr.write(captured.getvalue())
            raise
        message = _one_line(captured.getvalue(), args)
        raise ConfigError(f"{message}; see chunkrl {name} --help") from None


@contextlib.contextmanager
def _environ(values: dict):
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def _one_line(report: str, args: list[str]) -> str:
    """tyro's parse error as one line: its message, and the flags it suggests.

    tyro prints a box or (for an output that cannot encode one) plain text: a title, then
    sections between rules; the title is the box's top border or the first section."""
    sections, lines = [], []
    for row in report.strip().splitlines():
        text = row.strip().strip("│").strip()
        if row.lstrip().startswith(("╭", "╰")):
            continue
        if len(text) >= 3 and set(text) <= {"─", "-"}:  # a rule between sections
            sections.append(" ".join(lines))
            lines = []
        elif text:
            lines.append(text)
    sections.append(" ".join(lines))
    if not report.lstrip().startswith("╭"):
        sections = sections[1:]
    sections = [s for s in sections if s and not s.startswith("For full helptext")]
    message = (sections[0] if sections else "invalid arguments").rstrip(".")
    listed = ""
    if message.startswith("Unrecognized options:"):
        listed = message.split(":", 1)[1].strip()
        message = "Unrecognized options: " + (
            _unrecognized(listed, args) if listed else "none named (a flag written --name=?)"
        )
    hints = [s for s in sections if s.startswith(("Perhaps you meant", "Arguments similar to"))]
    wrong = set(listed.split(", "))
    flags = [f for hint in hints for f in re.findall(r"(--[\w.-]+)", hint) if f not in wrong]
    flags = list(dict.fromkeys(flags))
    if flags:
        message += f" (did you mean {' or '.join(flags)}?)"
    return message


def _unrecognized(listed: str, args: list[str]) -> str:
    """tyro's list of unrecognized arguments without the values of unrecognized flags."""
    tokens = listed.split(", ")
    flags = {t for t in tokens if t.startswith("--")}
    after_flag = {args[i + 1] for i, a in enumerate(args[:-1]) if a in flags}
    kept = [t for t in tokens if t in flags or t not in after_flag]
    return ", ".join(kept) or listed


def main(argv: list[str] | None = None) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    for noisy in ("OpenGL", "matplotlib", "absl", "tensorboard"):
        logging.getLogger(noisy).setLevel(logging.WARNING)
    commands = _commands()
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] not in commands:
        names = " | ".join(commands)
        if argv and argv[0] not in ("-h", "--help"):
            print(f"error: unknown command {argv[0]!r}; valid: {names}", file=sys.stderr)
            return 2
        print(
            f"usage: chunkrl {{{names}}} [--help]\n\n"
            + "\n".join(
                f"  {n:10s} {(c.__doc__ or '').strip().splitlines()[0]}"
                for n, (c, _, _) in commands.items()
            )
        )
        return 0
    cls, fn, presets = commands[argv[0]]
    cfg = None
    try:
        cfg = _parse(argv[0], cls, presets, argv[1:])
        fn(cfg)
    except (ChunkRLError, OSError) as e:  # OSError: a disk that is full, a folder not ours
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted{_resume_hint(cfg)}", file=sys.stderr)
        return 130
    return 0


def _resume_hint(cfg) -> str:
    """What an interrupted command left: a run's last checkpoint, a collect's demos so far."""
    from chunkrl.algos.training_state import latest_state
    from chunkrl.data.collect import partial_dir

    if isinstance(getattr(cfg, "out", None), Path) and hasattr(cfg, "resume"):  # collect
        partial = partial_dir(cfg.out)
        return (
            f"; {partial} keeps the demos so far: rerun with --resume" if partial.exists() else ""
        )
    run = getattr(cfg, "run", None)
    if run is None or not hasattr(run, "run_dir"):
        return ""
    if latest_state(run.run_dir) is None:
        return f" before the first checkpoint of {run.run_dir}"
    return f"; {run.run_dir} keeps its last checkpoint: rerun with --run.resume to continue"


if __name__ == "__main__":
    sys.exit(main())
