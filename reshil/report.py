"""The table a run ends with: the base policy against the trained one."""

from __future__ import annotations

from typing import TYPE_CHECKING

from reshil.config import TrainConfig
from reshil.evaluation import evaluate_actor

if TYPE_CHECKING:
    from reshil.train import Setup


def percent(value: float | None) -> str:
    """A rate as a whole percentage; '-' where there is none."""
    return "-" if value is None else f"{value:.0%}"


def minutes(value: float) -> str:
    """Simulated minutes as people read them: two significant digits under a minute, one
    decimal at most above.

        >>> minutes(20.0), minutes(2.5), minutes(19.98), minutes(0.714286), minutes(30 / 420)
        ('20', '2.5', '20', '0.71', '0.071')
    """
    return f"{value:.2g}" if value < 1 else f"{round(value, 1):g}"


def results_table(setup: Setup, config: TrainConfig, rows: list[dict], *, recipe: str) -> str:
    """The base policy against the trained run, as a markdown table: success and mean
    cycle time on the fixed evaluation configurations (no operator, no noise), and the
    intervention ratio in the first and in the last evaluation window of training."""
    demos = setup.policy_file.get("base_demonstrations")
    final = rows[-1]
    if setup.learner is None:  # a frozen policy: nothing was trained
        cycle = final["mean_cycle_time_s"]
        return "\n".join([
            f"| {config.task}, seed {config.seed} | success | cycle time (s) |", "|---|---|---|",
            f"| {recipe} (frozen, ACT-{demos}) | {percent(final['success_rate'])} | "
            f"{'-' if cycle is None else f'{cycle:.2f}'} |"])
    if demos is None:
        base, base_label = rows[0], "at the start (no base policy)"
    elif config.networks.zero_init:
        base, base_label = rows[0], f"ACT-{demos} base"  # zero init executes a_base exactly
    else:
        base, base_label = evaluate_actor(setup, residual=False), f"ACT-{demos} base"
    window = f"{minutes(config.evaluation.every_minutes)} min"
    first_window = rows[1]["intervention_ratio_window"] if len(rows) > 1 else None

    def cells(row: dict, ratio: float | None, when: str) -> str:
        cycle = row["mean_cycle_time_s"]
        shown_ratio = "-" if ratio is None else f"{ratio:.3f} ({when})"
        return (f"{percent(row['success_rate'])} | {'-' if cycle is None else f'{cycle:.2f}'} | "
                f"{shown_ratio}")

    return "\n".join([
        f"| {config.task}, seed {config.seed} | success | cycle time (s) | intervention ratio |",
        "|---|---|---|---|",
        f"| {base_label} | {cells(base, first_window, 'first ' + window)} |",
        f"| {recipe}, {minutes(final['simulated_minutes'])} min | "
        f"{cells(final, final['intervention_ratio_window'], 'last ' + window)} |",
    ])
