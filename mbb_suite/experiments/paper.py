"""The paper's figures and table, one function per ``make`` target (``mbb-suite figure NAME``).

Every target runs its sweep files (``baselines/sweeps/<name>*.toml``; finished cells are skipped, a
killed one resumes), aggregates the cells and writes ``RESULTS/figures/<name>.png``, ``<name>.csv``
(the numbers behind it) and ``<name>.json`` (budget, cells, wall time). All runs live in
``RESULTS/runs`` (shared between targets: fig2 and table1 read the same cells) and the gradient-probe
run of fig6 in ``RESULTS/probe``.

Budgets: the default is the paper's (the sweep files: 300K steps, 5 seeds); ``timesteps``/``seeds``
override it; ``quick`` runs the same pipeline at a tiny budget (1 seed, a few short PPO iterations,
a short TD3 warm-up) in about a minute per target, which is what the tests use. A results folder
holds a single budget: reusing it with another one is an error (see ``runner``).

==========  ======================================================================================
target      what
==========  ======================================================================================
fig2        return and success rate vs samples, PPO lambda = 1, baseline + 4 MBB variants, car/quad
table1      final return and success per variant and task: mean +- std and IQM with 95 % stratified
            bootstrap CIs (rliable), over seeds; plus the IQM success over both tasks
fig3        Trap-Goal goal and trap rates vs samples, baseline vs VI-fixed (lambda = 0.95), and
            example trajectories of the final policies
fig4        TD(lambda) MBB: car VI-fixed and quadrotor MPC-fixed at lambda = 0.95, 0.85 vs baseline
fig5        cosine similarity of estimated vs full-sample policy gradients over sample sizes 2^7...,
            Trap-Goal trap- and goal-reaching policies at iterations 20/40/60 (fig3's runs)
fig6        (a) raw advantage ranges per 10-iteration bin, (b) largest singular value of the
            covariance of 1024 per-sample gradients per iteration, VI-fixed vs ghost baseline
fig7        TD3 vs MBB-TD3, car and quadrotor
==========  ======================================================================================
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from mbb_suite.paths import data_dir

TARGETS = ("fig2", "table1", "fig3", "fig4", "fig5", "fig6", "fig7")
COLOURS = {"baseline": "#d62728", "vi-fixed": "#1f77b4", "vi-update": "#17becf", "mpc-fixed": "#2ca02c",
           "mpc-update": "#bcbd22"}
QUICK_PPO = {"n_steps": 128, "batch_size": 64, "n_epochs": 2}
QUICK_TD3 = {"learning_starts": 1000, "batch_size": 64}


@dataclass(frozen=True)
class Budget:
    """How much of the paper's experiment to run: ``None`` fields keep the sweep file's values."""

    timesteps: int | None = None
    seeds: int | None = None
    quick: bool = False
    protocol: str = "paper"      # the training machinery (mbb_suite.rl.protocol): the reference's by default
    v0: bool = False             # the v0 tasks (car_v0, ...) instead of the v1 ones

    def __post_init__(self) -> None:
        from mbb_suite._io import check_choice, check_int
        from mbb_suite.rl.protocol import PROTOCOLS

        check_int("--timesteps", self.timesteps, 1, optional=True)
        check_int("--seeds", self.seeds, 1, optional=True)
        check_choice("--protocol", self.protocol, tuple(PROTOCOLS))

    @property
    def label(self) -> str:
        return self.label_for(None)

    def label_for(self, seeds_run: int | None) -> str:
        """The budget in words; ``seeds_run`` (the seeds a target actually used) replaces the default
        count, which is the sweep files' (5 for the paper's curves, 1 for fig6)."""
        setting = f"{'v0' if self.v0 else 'v1'} tasks, {self.protocol} protocol"
        if self.quick:
            return f"QUICK budget (1 seed, a few hundred steps): a pipeline check, not a result; {setting}"
        steps = f"{self.timesteps // 1000}K steps" if self.timesteps else "300K steps (paper)"
        n = self.seeds or seeds_run
        seeds = f"{n} seed{'' if n == 1 else 's'}" if n else "the sweep files' seeds (paper)"
        return f"budget: {steps} x {seeds}; {setting}"

    def apply(self, sweep):
        """The sweep with this budget applied (timesteps, seeds, quick hyper-parameters, protocol, v0 tasks)."""
        changes = {"protocol": self.protocol}
        if self.v0:
            changes["tasks"] = tuple(f"{t}_v0" if isinstance(t, str) else t for t in sweep.tasks)
        if self.quick:
            ppo = "ppo" in sweep.algos
            changes.update(timesteps=512 if ppo else 2000, seeds=(0,), eval_every=256 if ppo else 1000,
                           eval_episodes=1, replay_episodes=1, replay_every=2 if sweep.replay_every else 0,
                           snapshot_iterations=tuple(range(1, len(sweep.snapshot_iterations) + 1)),
                           overrides={"ppo": dict(QUICK_PPO), "td3": dict(QUICK_TD3)})
        if self.timesteps:
            changes["timesteps"] = self.timesteps
        if self.seeds:
            changes["seeds"] = tuple(range(self.seeds))
        return replace(sweep, **changes)


def _sweeps(name: str) -> list[Path]:
    files = sorted(data_dir("baselines").joinpath("sweeps").glob(f"{name}*.toml"))
    if not files:
        raise FileNotFoundError(f"no sweep file baselines/sweeps/{name}*.toml")
    return files


def run_sweeps(name: str, budget: Budget, results: Path, workers: int | None = None, progress: bool = True):
    """Run the sweep files of ``name`` under ``budget`` into ``results``; returns the applied sweeps."""
    from mbb_suite.experiments.sweep import load_sweep, run_sweep

    sweeps = []
    for path in _sweeps(name):
        sweep = budget.apply(load_sweep(path))
        sweep = replace(sweep, out=str(results / Path(sweep.out).name))
        statuses = run_sweep(sweep, "inline" if workers == 1 else "local", workers, progress=progress)
        failed = [s for s in statuses if s["status"] == "failed"]
        if failed:
            details = "\n".join(f"  {s['cell']}: {s['error']}" for s in failed)
            raise RuntimeError(f"{len(failed)} cell(s) of {path.name} failed:\n{details}")
        sweeps.append(sweep)
    return sweeps


def _cell_dir(sweep, task: str, algo: str, variant: str, lam: float) -> Path:
    from mbb_suite.rl.protocol import suffix

    lam_tag = f"lam{lam:g}" if algo == "ppo" else "lam-"
    tag = suffix(sweep.protocol, sweep.protocol_options, algo, variant)
    return Path(sweep.out) / task / f"{algo}-{variant}-{lam_tag}{tag}"


def _write_csv(path: Path, fields: list[str], rows: list[dict]) -> Path:
    from mbb_suite._io import atomic_path

    with atomic_path(path) as tmp, tmp.open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fields)
        writer.writeheader()
        writer.writerows(rows)
    return path


def _subplots(rows: int, cols: int, panel: tuple[float, float], **kwargs):
    """A figure of ``rows x cols`` panels of ``panel`` inches each; ``axes`` is always 2-D."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt.subplots(rows, cols, figsize=(panel[0] * cols, panel[1] * rows), dpi=110, squeeze=False, **kwargs)


def _label(variant: str, lam: float | None = None) -> str:
    return variant if lam is None else f"{variant} λ={lam:g}"


CURVE_FIELDS = ["task", "series", "metric", "timesteps", "mean", "std", "seeds"]


def _curve(ax, rows: list, cell: Path, column: str, task: str, series: str, colour=None, style="-") -> None:
    """Plot a cell's band (``curves.plot_band``) and add its numbers to ``rows`` (CURVE_FIELDS)."""
    from mbb_suite.experiments.curves import plot_band

    steps, mean, std, n = plot_band(ax, cell, column, series, colour, style)
    rows += [{"task": task, "series": series, "metric": column, "timesteps": int(s), "mean": float(m),
              "std": float(d), "seeds": n} for s, m, d in zip(steps, mean, std)]


def _finish(fig, title: str, out_dir: Path, name: str, budget: Budget, rows, fields, started: float,
            cells: list[str], extra: dict | None = None) -> Path:
    """Title the figure with its budget; write NAME.png, NAME.csv and NAME.json."""
    from mbb_suite._io import write_text
    from mbb_suite.experiments.figures import save_figure

    seeds_run = max((len(list(Path(c).glob("seed*"))) for c in cells), default=0) or None
    label = budget.label_for(seeds_run)
    fig.suptitle(f"{title} — {label}", fontsize=9)
    png = save_figure(fig, out_dir / f"{name}.png")
    _write_csv(out_dir / f"{name}.csv", fields, rows)
    meta = {"target": name, "budget": label, "timesteps": budget.timesteps, "seeds": budget.seeds or seeds_run,
            "quick": budget.quick, "cells": cells, "wall_s": round(time.time() - started, 1), **(extra or {})}
    write_text(out_dir / f"{name}.json", json.dumps(meta, indent=2))
    return png


def _cells_of(sweeps) -> list[str]:
    return sorted({str(Path(c.run_dir()).parent) for s in sweeps for c in s.cells()})


# --- fig2 / table1 / fig4 / fig7: learning curves ------------------------------------------------

def fig2(results: Path, budget: Budget, workers=None) -> Path:
    """Return and success rate vs samples, PPO lambda = 1, every variant, car and quadrotor."""
    started = time.time()
    (sweep,) = run_sweeps("fig2", budget, results, workers)
    fig, axes = _subplots(2, len(sweep.tasks), (6, 3.75))
    rows: list[dict] = []
    for j, task in enumerate(sweep.tasks):
        for i, (column, ylabel) in enumerate((("mean_return", "average return"), ("success_rate", "success rate"))):
            ax = axes[i, j]
            for variant in sweep.variants:
                _curve(ax, rows, _cell_dir(sweep, task, "ppo", variant, 1.0), column, task, variant,
                       COLOURS.get(variant))
            ax.set(xlabel="training samples (x1000)", ylabel=f"{ylabel} (last 100 episodes)", title=f"{task}, λ = 1")
            ax.grid(alpha=0.3)
        axes[0, j].legend(fontsize=8)
    title = "Fig. 2: PPO with a model-based baseline vs the learned V^π"
    return _finish(fig, title, results / "figures", "fig2", budget, rows, CURVE_FIELDS, started, _cells_of([sweep]))


def fig4(results: Path, budget: Budget, workers=None) -> Path:
    """Return vs samples of MBB and the baseline with the TD(lambda) return, lambda = 0.95 and 0.85."""
    started = time.time()
    sweeps = run_sweeps("fig4", budget, results, workers)
    fig, axes = _subplots(1, len(sweeps), (6, 4.2))
    rows: list[dict] = []
    for ax, sweep in zip(axes[0], sweeps):
        (task,) = sweep.tasks
        for variant in sweep.variants:
            for lam, style in zip(sweep.lams, ("-", "--", ":")):
                _curve(ax, rows, _cell_dir(sweep, task, "ppo", variant, lam), "mean_return", task,
                       _label(variant, lam), COLOURS.get(variant), style)
        ax.set(xlabel="training samples (x1000)", ylabel="average return (last 100 episodes)", title=task)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    title = "Fig. 4: MBB with the TD(λ) return"
    return _finish(fig, title, results / "figures", "fig4", budget, rows, CURVE_FIELDS, started, _cells_of(sweeps))


def fig7(results: Path, budget: Budget, workers=None) -> Path:
    """Training return vs iterations (1K steps) of TD3 and MBB-TD3, car and quadrotor."""
    started = time.time()
    (sweep,) = run_sweeps("fig7", budget, results, workers)
    fig, axes = _subplots(1, len(sweep.tasks), (6, 4.2))
    rows: list[dict] = []
    for ax, task in zip(axes[0], sweep.tasks):
        for variant in sweep.variants:
            _curve(ax, rows, _cell_dir(sweep, task, "td3", variant, 1.0), "mean_return", task, variant,
                   COLOURS.get(variant))
        ax.set(xlabel="training iterations (1 = 1000 steps)", ylabel="average training return (last 100 episodes)",
               title=f"{task}: TD3")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    title = "Fig. 7: TD3 vs MBB-TD3 (V^M target)"
    return _finish(fig, title, results / "figures", "fig7", budget, rows, CURVE_FIELDS, started, _cells_of([sweep]))


TABLE_FIELDS = ["task", "variant", "seeds", "return_mean", "return_std", "success_mean", "success_std",
                "return_iqm", "return_iqm_low", "return_iqm_high", "success_iqm", "success_iqm_low",
                "success_iqm_high"]


def final_scores(cell: Path) -> tuple[np.ndarray, np.ndarray]:
    """Per-seed final average return and success rate (the last progress row: last 100 episodes)."""
    from mbb_suite.experiments.curves import load_cell

    return load_cell(cell, "mean_return")[1][:, -1], load_cell(cell, "success_rate")[1][:, -1]


def iqm_intervals(scores: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> dict[str, tuple]:
    """IQM and its 95 % stratified-bootstrap CI (rliable) per key; ``scores[k]`` is (runs x tasks)."""
    import warnings

    from rliable import library as rly
    from rliable import metrics

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", FutureWarning)   # arch's RandomState deprecation notice
        point, interval = rly.get_interval_estimates(
            scores, lambda x: np.array([metrics.aggregate_iqm(x)]), reps=reps,
            random_state=np.random.RandomState(seed))
    return {k: (float(point[k][0]), float(interval[k][0, 0]), float(interval[k][1, 0])) for k in scores}


def table1(results: Path, budget: Budget, workers=None) -> Path:
    """Final return and success per variant and task (fig2's runs): mean +- std, IQM [95 % CI]."""
    started = time.time()
    (sweep,) = run_sweeps("fig2", budget, results, workers)
    rows, success_by_variant = [], {}
    for task in sweep.tasks:
        returns, successes = {}, {}
        for variant in sweep.variants:
            returns[variant], successes[variant] = final_scores(_cell_dir(sweep, task, "ppo", variant, 1.0))
        r_iqm = iqm_intervals({v: x[:, None] for v, x in returns.items()})
        s_iqm = iqm_intervals({v: x[:, None] for v, x in successes.items()})
        for v in sweep.variants:
            success_by_variant.setdefault(v, []).append(successes[v])
            rows.append({"task": task, "variant": v, "seeds": len(returns[v]),
                         "return_mean": returns[v].mean(), "return_std": returns[v].std(),
                         "success_mean": successes[v].mean(), "success_std": successes[v].std(),
                         "return_iqm": r_iqm[v][0], "return_iqm_low": r_iqm[v][1], "return_iqm_high": r_iqm[v][2],
                         "success_iqm": s_iqm[v][0], "success_iqm_low": s_iqm[v][1],
                         "success_iqm_high": s_iqm[v][2]})
    n = min(len(x) for xs in success_by_variant.values() for x in xs)
    overall = iqm_intervals({v: np.stack([x[:n] for x in xs], axis=1) for v, xs in success_by_variant.items()})
    for v, (point, low, high) in overall.items():
        rows.append({"task": "all", "variant": v, "seeds": n, "success_iqm": point, "success_iqm_low": low,
                     "success_iqm_high": high})   # returns have no common scale across tasks: left empty
    out_dir = results / "figures"
    _markdown_table(out_dir / "table1.md", rows, budget)
    groups = [*sweep.tasks, "all"]
    fig, axes = _subplots(1, len(groups), (4, 3.2), sharey=True)
    for ax, group in zip(axes[0], groups):
        sub = [r for r in rows if r["task"] == group]
        y = np.arange(len(sub))
        for k, r in enumerate(sub):
            ax.plot([r["success_iqm_low"], r["success_iqm_high"]], [k, k], lw=6, alpha=0.5,
                    color=COLOURS.get(r["variant"]))
            ax.plot(r["success_iqm"], k, "k|", ms=12)
        ax.set_yticks(y, [r["variant"] for r in sub])
        ax.set(xlim=(-0.05, 1.05), xlabel="final success rate: IQM, 95 % CI", title=group)
        ax.grid(alpha=0.3, axis="x")
    title = "Table 1: final performance"
    return _finish(fig, title, out_dir, "table1", budget, rows, TABLE_FIELDS, started, _cells_of([sweep]),
                   {"markdown": str(out_dir / "table1.md")})


def _markdown_table(path: Path, rows: list[dict], budget: Budget) -> None:
    from mbb_suite._io import write_text

    def ci(r, key):
        return f"{r[key]:.2f} [{r[key + '_low']:.2f}, {r[key + '_high']:.2f}]"

    lines = [f"Final performance ({budget.label}); mean ± std over seeds, IQM [95 % stratified-bootstrap CI].", "",
             "| task | variant | seeds | return | success | IQM return | IQM success |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["task"] == "all":
            lines.append(f"| all tasks | {r['variant']} | {r['seeds']} | | | | {ci(r, 'success_iqm')} |")
        else:
            lines.append(f"| {r['task']} | {r['variant']} | {r['seeds']} | {r['return_mean']:.0f} ± {r['return_std']:.0f} "
                         f"| {r['success_mean']:.2f} ± {r['success_std']:.2f} | {r['return_iqm']:.0f} "
                         f"[{r['return_iqm_low']:.0f}, {r['return_iqm_high']:.0f}] | {ci(r, 'success_iqm')} |")
    write_text(path, "\n".join(lines) + "\n")


# --- fig3: Trap-Goal ------------------------------------------------------------------------------

def _trajectories(cell: Path, task, episodes: int, seed: int) -> list:
    from mbb_suite.experiments.policies import ModelPolicy
    from mbb_suite import envs
    from mbb_suite.viz.rerun import run_episode

    policy = ModelPolicy(sorted(cell.glob("seed*"))[0])
    env = envs.make(task)
    try:
        return [run_episode(env, policy, seed=seed + k, index=k) for k in range(episodes)]
    finally:
        env.close()


def fig3(results: Path, budget: Budget, workers=None, episodes: int = 5) -> Path:
    """Trap-Goal goal and trap rates vs samples, and ``episodes`` trajectories of each arm's seed-0 policy."""
    from mbb_suite import task as task_lib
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
                   COLOURS.get(variant))
        ax.set(xlabel="training samples (x1000)", ylabel=f"{title} (last 100 episodes)", title=f"{title}, λ = {lam:g}",
               ylim=(-0.05, 1.05))
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    trajectory_rows = []
    for ax, variant in zip(axes[2:], sweep.variants):
        cell = _cell_dir(sweep, task_name, "ppo", variant, lam)
        arena_axes(ax, task)
        for ep in _trajectories(cell, task, episodes, seed=30_000):
            p = task.position(ep.states)
            ax.plot(p[:, 0], p[:, 1], color=EVENT_COLOURS.get(ep.outcome, "#1f77b4"), lw=1.3)
            ax.plot(*p[0], "o", color=EVENT_COLOURS.get(ep.outcome, "#1f77b4"), ms=3)
            trajectory_rows.append({"variant": variant, "episode": ep.index, "seed": ep.seed, "outcome": ep.outcome,
                                    "steps": ep.steps, "return": ep.total_reward})
        ax.set_title(f"{variant}, seed 0: {episodes} episodes\n(blue goal, pink trap, red collision, grey timeout)",
                     fontsize=8)
    _write_csv(results / "figures" / "fig3_trajectories.csv", ["variant", "episode", "seed", "outcome", "steps",
                                                               "return"], trajectory_rows)
    title = "Fig. 3: Trap-Goal"
    return _finish(fig, title, results / "figures", "fig3", budget, rows, CURVE_FIELDS, started, _cells_of([sweep]),
                   {"trajectories": trajectory_rows})


# --- fig5: gradient correctness -----------------------------------------------------------------------

FIG5_FIELDS = ["policy", "run", "iteration", "train_goal_rate", "train_trap_rate", "sample_goal_rate",
               "sample_trap_rate", "log2_n", "n", "pair", "cosine"]
PAIRS = {"mbb_est_vs_baseline_gt": ("mbb", "baseline"), "baseline_est_vs_baseline_gt": ("baseline", "baseline"),
         "mbb_est_vs_mbb_gt": ("mbb", "mbb"), "baseline_est_vs_mbb_gt": ("baseline", "mbb")}


def _rates_at(run_dir: Path, timesteps: int) -> tuple[float, float]:
    with (run_dir / "progress.csv").open() as fh:
        rows = [r for r in csv.DictReader(fh) if int(r["timesteps"]) <= timesteps]
    if not rows:
        raise ValueError(f"{run_dir}: no progress row at or before {timesteps} steps")
    return float(rows[-1]["success_rate"]), float(rows[-1]["trap_rate"])


def choose_trap_and_goal_runs(sweep, iteration: int, n_steps: int) -> dict[str, dict]:
    """The goal-reaching and the trap-reaching run of a Trap-Goal sweep, by their training goal and trap
    rates (last 100 episodes) at ``iteration``: the largest goal - trap and trap - goal margins, from
    different runs. ``qualified`` says whether the margin is positive (else the run is only the closest)."""
    candidates = []
    for cfg in sweep.cells():
        goal, trap = _rates_at(cfg.run_dir(), iteration * n_steps)
        candidates.append({"run": cfg.run_dir(), "variant": cfg.variant, "goal": goal, "trap": trap})
    goal_run = max(candidates, key=lambda c: (c["goal"] - c["trap"], c["goal"]))
    rest = [c for c in candidates if c is not goal_run] or candidates
    trap_run = max(rest, key=lambda c: (c["trap"] - c["goal"], c["trap"]))
    return {"goal": {**goal_run, "qualified": goal_run["goal"] > goal_run["trap"]},
            "trap": {**trap_run, "qualified": trap_run["trap"] > trap_run["goal"]}}


def collect_samples(model, task, n: int, seed: int) -> dict[str, np.ndarray]:
    """``n`` transitions of the stochastic policy of ``model`` on ``task`` (a fresh episode at the start)."""
    import torch

    from mbb_suite import envs

    env = envs.make(task)
    obs_buf = np.zeros((n, task.obs_dim), dtype=np.float32)
    act_buf = np.zeros((n, 2), dtype=np.float32)
    rew, starts = np.zeros(n), np.zeros(n)
    events = []
    torch.manual_seed(seed)
    obs, _ = env.reset(seed=seed)
    start = True
    for t in range(n):
        with torch.no_grad():   # the unclipped sample, as PPO stores it: log pi is of this action
            action = model.policy(torch.as_tensor(obs[None]))[0].numpy()[0]
        obs_buf[t], act_buf[t], starts[t] = obs, action, start
        obs, reward, done, _, info = env.step(np.clip(action, -1, 1))
        rew[t], start = reward, done
        if done:
            events.append(info["event"])
            obs, _ = env.reset()
    env.close()
    return {"obs": obs_buf, "actions": act_buf, "rewards": rew, "episode_starts": starts, "last_obs": obs,
            "last_done": float(start), "events": np.array(events)}


def advantages_on(samples: dict, values, gamma: float, lam: float) -> np.ndarray:
    """GAE(lambda) advantages of collected samples against a value module (raw observations -> (N, 1))."""
    import torch

    from mbb_suite.rl.ppo import gae

    with torch.no_grad():
        v = values(torch.as_tensor(samples["obs"])).numpy().reshape(-1, 1)
        last = values(torch.as_tensor(samples["last_obs"][None])).numpy().reshape(1)
    return gae(samples["rewards"][:, None], v, samples["episode_starts"][:, None], last,
               np.array([samples["last_done"]]), gamma, lam).ravel()


def cosine_curves(grads: dict[str, np.ndarray], minibatch: int, seed: int = 0, windows: int = 100,
                  max_window_minibatches: int = 512) -> list[dict]:
    """cos(EST(N), GT) for N = 2^7, 2^8, ... up to all samples (paper_spec §9.2): GT is the mean of all
    minibatch gradients of an advantage type, EST(N) the mean over N contiguous samples, averaged over
    ``windows`` random windows while a window spans at most ``max_window_minibatches`` minibatches."""
    rng = np.random.default_rng(seed)
    grads = {k: np.asarray(g, dtype=np.float64) for k, g in grads.items()}
    total = len(next(iter(grads.values())))
    gt = {k: g.mean(axis=0) for k, g in grads.items()}
    prefix = {k: np.concatenate([np.zeros((1, g.shape[1])), np.cumsum(g, axis=0)]) for k, g in grads.items()}
    out = []
    x = 7
    while 2 ** x <= total * minibatch:
        m = 2 ** x // minibatch
        if m < 1:
            x += 1
            continue
        starts = rng.integers(0, total - m + 1, size=windows) if m <= max_window_minibatches and m < total \
            else np.array([0])
        for pair, (est, truth) in PAIRS.items():
            means = (prefix[est][starts + m] - prefix[est][starts]) / m
            cos = means @ gt[truth] / (np.linalg.norm(means, axis=1) * np.linalg.norm(gt[truth]) + 1e-30)
            out.append({"log2_n": x, "n": m * minibatch, "pair": pair, "cosine": float(cos.mean())})
        x += 1
    return out


def fig5(results: Path, budget: Budget, workers=None, samples: int | None = None, minibatch: int = 64) -> Path:
    """cos(EST, GT) of MBB and baseline gradient estimates on identical samples of fig3's snapshots."""
    from mbb_suite import task as task_lib
    from mbb_suite.experiments.runner import model_vm
    from mbb_suite.rl import MBBPPO
    from mbb_suite.rl.gradients import minibatch_gradients, standardise

    started = time.time()
    (sweep,) = run_sweeps("fig3", budget, results, workers)
    (task_name,) = sweep.tasks
    task = task_lib.load(task_name)
    (lam,) = sweep.lams
    samples = samples or (1024 if budget.quick else 102_400)
    n_steps = (sweep.overrides.get("ppo") or {}).get("n_steps", 1024)
    iterations = sweep.snapshot_iterations
    chosen = choose_trap_and_goal_runs(sweep, max(iterations), n_steps)
    fig, axes = _subplots(2, len(iterations), (4.2, 3.6), sharey=True)
    rows = []
    styles = {"mbb_est_vs_baseline_gt": ("#1f77b4", "-"), "baseline_est_vs_baseline_gt": ("#d62728", "-"),
              "mbb_est_vs_mbb_gt": ("#1f77b4", "--"), "baseline_est_vs_mbb_gt": ("#d62728", "--")}
    for i, kind in enumerate(("trap", "goal")):
        run = chosen[kind]
        for j, iteration in enumerate(iterations):
            model = MBBPPO.load(run["run"] / "snapshots" / f"iter{iteration:03d}.zip", device="cpu")
            vm = model_vm(model, task)
            data = collect_samples(model, task, samples, seed=40_000 + iteration)
            raw = {"mbb": advantages_on(data, vm, model.gamma, lam),
                   "baseline": advantages_on(data, model.v_pi, model.gamma, lam)}
            grads = {k: minibatch_gradients(model.policy, data["obs"], data["actions"], standardise(a), minibatch)
                     for k, a in raw.items()}
            events = data["events"]
            goal_rate = float(np.mean(events == "goal")) if len(events) else math.nan
            trap_rate = float(np.mean(events == "trap")) if len(events) else math.nan
            train_goal, train_trap = _rates_at(run["run"], iteration * n_steps)
            ax = axes[i, j]
            curve = cosine_curves(grads, minibatch, seed=iteration)
            for pair, (colour, style) in styles.items():
                pts = [r for r in curve if r["pair"] == pair]
                est, gt = pair.replace("_gt", "").split("_est_vs_")
                ax.plot([r["log2_n"] for r in pts], [r["cosine"] for r in pts], style, color=colour, marker=".",
                        label=f"{est} EST vs {gt} GT")
            for r in curve:
                rows.append({"policy": kind, "run": f"{run['variant']}/{run['run'].name}", "iteration": iteration,
                             "train_goal_rate": train_goal, "train_trap_rate": train_trap,
                             "sample_goal_rate": goal_rate, "sample_trap_rate": trap_rate, **r})
            ax.set(title=f"π_{'Tr' if kind == 'trap' else 'G'}^{iteration} ({run['variant']} {run['run'].name}): "
                         f"goal {goal_rate:.2f}, trap {trap_rate:.2f}", xlabel="log2 sample size", ylim=(-0.2, 1.05))
            ax.title.set_fontsize(8)
            ax.grid(alpha=0.3)
        axes[i, 0].set_ylabel(f"{kind}-reaching policy: cosine similarity")
    axes[0, 0].legend(fontsize=7)
    title = f"Fig. 5: gradient estimates vs full-sample gradients, {samples} samples, λ = {lam:g}"
    chosen_meta = {k: {**v, "run": str(v["run"])} for k, v in chosen.items()}
    return _finish(fig, title, results / "figures", "fig5", budget, rows, FIG5_FIELDS, started, _cells_of([sweep]),
                   {"chosen_runs": chosen_meta, "samples": samples})


# --- fig6: advantage ranges and gradient variance -----------------------------------------------

FIG6_FIELDS = ["panel", "series", "x", "min", "q25", "median", "q75", "max", "value"]


def fig6(results: Path, budget: Budget, workers=None, bin_iterations: int = 10, max_iterations: int = 150) -> Path:
    """(a) raw advantages pooled per ``bin_iterations``; (b) gradient-covariance norm per iteration."""
    from mbb_suite.rl.gradients import read_probe_rows

    started = time.time()
    (sweep,) = run_sweeps("fig6", budget, results, workers)
    (cfg,) = sweep.cells()
    probe = cfg.run_dir() / "probe"
    files = sorted(probe.glob("iter*.npz"))[:max_iterations]
    if not files:
        raise ValueError(f"{probe}: no probe records")
    bin_iterations = min(bin_iterations, max(1, len(files) // 2)) if budget.quick else bin_iterations
    pooled: dict[int, dict[str, list]] = {}
    for path in files:
        k = int(path.stem[4:]) // bin_iterations
        with np.load(path) as z:
            for series in ("mbb", "baseline"):
                pooled.setdefault(k, {"mbb": [], "baseline": []})[series].append(z[series])
    fig, ((ax_a, ax_b),) = _subplots(1, 2, (6, 4.4))
    rows = []
    bins = sorted(pooled)
    for offset, series, colour, name in ((-0.2, "mbb", "#1f77b4", "VI-fixed (V^M)"),
                                          (0.2, "baseline", "#d62728", "baseline (ghost V^π)")):
        data = [np.concatenate(pooled[b][series]) for b in bins]
        ax_a.boxplot(data, positions=np.array(bins) + offset, widths=0.35, showfliers=False, patch_artist=True,
                     boxprops=dict(facecolor=colour, alpha=0.4), medianprops=dict(color=colour), label=name)
        for b, d in zip(bins, data):
            q = np.percentile(d, [0, 25, 50, 75, 100])
            rows.append({"panel": "a", "series": series, "x": b, "min": q[0], "q25": q[1], "median": q[2],
                         "q75": q[3], "max": q[4]})
    ax_a.set_xticks(bins, [str(b) for b in bins])
    ax_a.set(xlabel=f"iteration bin ({bin_iterations} iterations each)", ylabel="advantage estimate (raw)",
             title="(a) advantage ranges")
    ax_a.legend(fontsize=8)
    ax_a.grid(alpha=0.3)
    probe_rows = read_probe_rows(probe / "gradients.csv")
    its = sorted(probe_rows)
    for series, colour, name in (("baseline", "#1f77b4", "baseline (ghost V^π)"), ("mbb", "#ff7f0e", "VI-fixed")):
        values = [probe_rows[i][f"sigma_{series}"] for i in its]
        ax_b.plot(its, values, ".", color=colour, label=name, ms=4)
        rows += [{"panel": "b", "series": series, "x": i, "value": v} for i, v in zip(its, values)]
    ax_b.set(xlabel="training iteration", ylabel="largest singular value of Cov(g_i) (K = 1024 or the batch)",
             title="(b) policy-gradient variance")
    ax_b.legend(fontsize=8)
    ax_b.grid(alpha=0.3)
    title = f"Fig. 6: car VI-fixed λ = 1 ({cfg.run_dir()})"
    return _finish(fig, title, results / "figures", "fig6", budget, rows, FIG6_FIELDS, started, _cells_of([sweep]))


FIGURES = {"fig2": fig2, "table1": table1, "fig3": fig3, "fig4": fig4, "fig5": fig5, "fig6": fig6, "fig7": fig7}


def make_target(name: str, results: "str | Path" = "results", budget: Budget = Budget(), workers: int | None = None
                ) -> Path:
    """Run one target (``fig2`` ... ``fig7``, ``table1``) and return the PNG it wrote."""
    if name not in FIGURES:
        raise ValueError(f"unknown target {name!r}, expected one of {', '.join(TARGETS)} or 'all'")
    return FIGURES[name](Path(results), budget, workers)


def add_figure_parser(subparsers) -> None:
    p = subparsers.add_parser("figure", help="reproduce a figure/table of the paper (runs its sweep, then plots)")
    p.add_argument("name", choices=[*TARGETS, "all"])
    p.add_argument("--results", default="results", help="results root: runs in RESULTS/runs, figures in RESULTS/figures")
    p.add_argument("--quick", action="store_true", help="tiny budget (a pipeline check in about a minute)")
    p.add_argument("--timesteps", type=int, help="steps per run (default: the paper's 300K)")
    p.add_argument("--seeds", type=int, help="seeds per cell (default: the paper's 5)")
    p.add_argument("--workers", type=int, help="parallel cells (default: all cores; 1 runs them in this process)")
    p.add_argument("--protocol", default="paper", help="training machinery: paper (the reference's, default) | fair")
    p.add_argument("--v0", action="store_true", help="the v0 tasks (car_v0, quadrotor_v0, trap_goal_v0)")
    p.set_defaults(func=_run_figure)


def _run_figure(args) -> int:
    from mbb_suite._io import check_int

    check_int("--workers", args.workers, 1, optional=True)
    budget = Budget(args.timesteps, args.seeds, args.quick, args.protocol, args.v0)
    for name in TARGETS if args.name == "all" else (args.name,):
        started = time.time()
        png = make_target(name, args.results, budget, args.workers)
        print(f"{name}: wrote {png}, {png.with_suffix('.csv')} ({time.time() - started:.0f} s, {budget.label})")
    return 0
