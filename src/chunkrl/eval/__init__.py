"""Rollouts over fixed seeds, metrics, tables, plots and videos."""

from chunkrl.eval.metrics import (
    bootstrap_ci,
    shortest_fraction_mean,
    stratified_success_ci,
    success_ci,
    summarize,
)
from chunkrl.eval.report import markdown_table, summarize_results, write_report
from chunkrl.eval.rollout import EpisodeResult, eval_venv, evaluate

__all__ = [
    "EpisodeResult",
    "bootstrap_ci",
    "success_ci",
    "eval_venv",
    "evaluate",
    "markdown_table",
    "shortest_fraction_mean",
    "stratified_success_ci",
    "summarize",
    "summarize_results",
    "write_report",
]
