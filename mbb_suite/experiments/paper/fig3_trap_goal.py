"""fig3: Trap-Goal goal and trap rates vs samples, baseline vs VI-fixed (lambda = 0.95), and example
trajectories of the final policies (``fig3_trajectories.csv``). fig5 reuses these runs.
"""

from __future__ import annotations

import time
from collections import Counter
from pathlib import Path

from mbb_suite.experiments.paper.common import (
    COLOURS, CURVE_FIELDS, CURVE_NOTE, CURVE_STATISTIC, Budget, _cell_dir, _cells_of, _curve, _finish, _subplots,
    _write_csv, run_sweeps,
)


TRAJECTORY_FIELDS = ["variant", "run_seed", "episode", "seed", "outcome", "steps", "return"]


def _trajectories(cell: Path, task, episodes: int, seed: int, seeds=None) -> list:
    """``episodes`` episodes of every finished seed's final policy (``seeds``: of these seeds only):
    ``[(run seed, EpisodeRecord)]``. One seed's policy would hide what the others learned (the trap, for
    the baseline)."""
    from mbb_suite.experiments.policies import ModelPolicy
    from mbb_suite import envs
    from mbb_suite.experiments.episodes import run_episode

    env = envs.make(task)
    out = []
    try:
        runs = sorted((int(d.name[4:]), d) for d in cell.glob("seed*") if (d / "DONE").exists()
                      and (seeds is None or int(d.name[4:]) in set(seeds)))
        for run_seed, run in runs:
            policy = ModelPolicy(run)
            out += [(run_seed, run_episode(env, policy, seed=seed + k, index=k)) for k in range(episodes)]
    finally:
        env.close()
    return out


def fig3(results: Path, budget: Budget, workers=None, episodes: int = 1) -> Path:
    """Trap-Goal goal and trap rates vs samples, and ``episodes`` trajectories of each seed's final policy
    per arm."""
    from mbb_suite import task as task_lib
    from mbb_suite.experiments.curves import steps_axis
    from mbb_suite.experiments.figures import arena_axes, EVENT_COLOURS

    started = time.time()
    (sweep,) = run_sweeps("fig3", budget, results, workers)
    (task_name,) = sweep.tasks
    task = task_lib.load(task_name)
    (lam,) = sweep.lams
    fig, (axes,) = _subplots(1, 2 + len(sweep.variants), (4.6, 4.2))
    rows: list[dict] = []
    for ax, column, title in ((axes[0], "success_rate", "goal rate"), (axes[1], "trap_rate", "trap rate")):
        for variant in sweep.variants:
            _curve(ax, rows, _cell_dir(sweep, task_name, "ppo", variant, lam), column, task_name, variant,
                   COLOURS.get(variant), seeds=sweep.seeds)
        steps_axis(ax)
        ax.set(ylabel=f"{title} (last 100 episodes)", title=f"{title}, λ = {lam:g}", ylim=(-0.05, 1.05))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    trajectory_rows = []
    for ax, variant in zip(axes[2:], sweep.variants):
        cell = _cell_dir(sweep, task_name, "ppo", variant, lam)
        arena_axes(ax, task)
        runs = _trajectories(cell, task, episodes, seed=30_000, seeds=sweep.seeds)
        for run_seed, ep in runs:
            p = task.position(ep.states)
            ax.plot(p[:, 0], p[:, 1], color=EVENT_COLOURS.get(ep.outcome, "#1f77b4"), lw=1.3)
            ax.plot(*p[0], "o", color=EVENT_COLOURS.get(ep.outcome, "#1f77b4"), ms=3)
            trajectory_rows.append({"variant": variant, "run_seed": run_seed, "episode": ep.index, "seed": ep.seed,
                                    "outcome": ep.outcome, "steps": ep.steps, "return": ep.total_reward})
        outcomes = ", ".join(f"{n} {o}" for o, n in sorted(Counter(ep.outcome for _, ep in runs).items()))
        ax.set_title(f"{variant}: each seed's final policy ({len({r for r, _ in runs})} x {episodes} episode"
                     f"{'s' if episodes > 1 else ''})\n{outcomes}\n(blue goal, pink trap, red collision, grey timeout; "
                     f"dashed: the trap)", fontsize=7.5)
    _write_csv(results / "figures" / f"{budget.stem('fig3')}_trajectories.csv", TRAJECTORY_FIELDS, trajectory_rows)
    title = f"Fig. 3: Trap-Goal (rates: {CURVE_NOTE})"
    return _finish(fig, title, results / "figures", "fig3", budget, rows, CURVE_FIELDS, started, _cells_of([sweep]),
                   {"statistic": CURVE_STATISTIC, "trajectories": trajectory_rows})
