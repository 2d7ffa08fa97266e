"""fig5: gradient correctness. On the Trap-Goal snapshots of fig3's runs (its ``snapshot_iterations``), a
trap- and a goal-reaching policy (``choose_trap_and_goal_runs``) each collect identical samples
(``collect_samples``); their GAE advantages against V^M and against the ghost V^pi
(``advantages_on``) give per-minibatch policy gradients, and ``cosine_curves`` compares estimates
from 2^7, 2^8, ... samples with the full-sample gradients, for the four pairs of ``PAIRS``.
"""

from __future__ import annotations

import csv
import math
import time
from pathlib import Path

import numpy as np

from mbb_suite.experiments.paper.common import Budget, _cells_of, _finish, _subplots, _sweeps, run_sweeps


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
        run_dir = cfg.run_dir()
        goal, trap = _rates_at(run_dir, iteration * n_steps)
        candidates.append({"run": run_dir, "variant": cfg.variant, "goal": goal, "trap": trap})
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
    """cos(EST(N), GT) for N = 2^7, 2^8, ... up to all samples (docs/results.md, "Fig. 5"): GT is the mean of all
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


def _pair_label(pair: str) -> str:
    """``mbb_est_vs_baseline_gt`` -> ``mbb EST vs baseline GT``."""
    est, gt = pair.replace("_gt", "").split("_est_vs_")
    return f"{est} EST vs {gt} GT"


def check_snapshot_budget(budget: Budget) -> None:
    """Refuse, before any training, a budget whose fig3 runs stop before fig3's last snapshot iteration."""
    from mbb_suite.io.checks import UserError
    from mbb_suite.experiments.sweep import load_sweep

    (path,) = _sweeps("fig3")
    sweep = budget.apply(load_sweep(path))
    if sweep.timesteps is None:          # the YAML's 300K: past any snapshot fig3.toml keeps
        return
    n_steps = (sweep.overrides.get("ppo") or {}).get("n_steps", 1024)
    last = sweep.timesteps // n_steps
    late = [k for k in sweep.snapshot_iterations if k > last]
    if late:
        need = max(sweep.snapshot_iterations) * n_steps
        raise UserError(f"fig5 reads fig3's policy snapshots at iterations "
                        f"{', '.join(map(str, sweep.snapshot_iterations))} ({path.name}); {sweep.timesteps} steps "
                        f"stop at iteration {last}, before {', '.join(map(str, late))}: use TIMESTEPS >= {need}")


def fig5(results: Path, budget: Budget, workers=None, samples: int | None = None, minibatch: int = 64) -> Path:
    """cos(EST, GT) of MBB and baseline gradient estimates on identical samples of fig3's snapshots."""
    from mbb_suite import task as task_lib
    from mbb_suite.rl.common import model_vm
    from mbb_suite.rl import MBBPPO
    from mbb_suite.rl.gradients import minibatch_gradients, standardise

    started = time.time()
    check_snapshot_budget(budget)
    (sweep,) = run_sweeps("fig3", budget, results, workers)
    (task_name,) = sweep.tasks
    task = task_lib.load(task_name)
    (lam,) = sweep.lams
    samples = samples or (1024 if budget.quick else 102_400)
    n_steps = (sweep.overrides.get("ppo") or {}).get("n_steps", 1024)
    iterations = sweep.snapshot_iterations
    chosen = choose_trap_and_goal_runs(sweep, max(iterations), n_steps)
    rows = []
    for kind in ("trap", "goal"):
        run = chosen[kind]
        for iteration in iterations:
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
            for r in cosine_curves(grads, minibatch, seed=iteration):
                rows.append({"policy": kind, "run": f"{run['variant']}/{run['run'].name}", "iteration": iteration,
                             "train_goal_rate": train_goal, "train_trap_rate": train_trap,
                             "sample_goal_rate": goal_rate, "sample_trap_rate": trap_rate, **r})
    fig = draw(rows)
    title = f"Fig. 5: gradient estimates vs full-sample gradients, {samples} samples, λ = {lam:g}"
    chosen_meta = {k: {**v, "run": str(v["run"])} for k, v in chosen.items()}
    return _finish(fig, title, results / "figures", "fig5", budget, rows, FIG5_FIELDS, started, _cells_of([sweep]),
                   {"chosen_runs": chosen_meta, "samples": samples})


STYLES = {"mbb_est_vs_baseline_gt": ("#1f77b4", "-"), "baseline_est_vs_baseline_gt": ("#d62728", "-"),
          "mbb_est_vs_mbb_gt": ("#1f77b4", "--"), "baseline_est_vs_mbb_gt": ("#d62728", "--")}


def draw(rows: list[dict]):
    """fig5's panels from its rows (FIG5_FIELDS, as the CSV holds them): one row of panels per policy (trap,
    goal), one column per snapshot iteration, the four pairs' cosine curves; the y axis shared and wide
    enough for the lowest cosine (none is cut)."""
    iterations = sorted({int(r["iteration"]) for r in rows})
    fig, axes = _subplots(2, len(iterations), (4.2, 3.6), sharey=True)
    for i, kind in enumerate(("trap", "goal")):
        for j, iteration in enumerate(iterations):
            mine = [r for r in rows if r["policy"] == kind and int(r["iteration"]) == iteration]
            ax = axes[i, j]
            for pair, (colour, style) in STYLES.items():
                pts = [r for r in mine if r["pair"] == pair]
                ax.plot([int(r["log2_n"]) for r in pts], [float(r["cosine"]) for r in pts], style, color=colour,
                        marker=".", label=_pair_label(pair))
            if mine:
                r = mine[0]
                ax.set_title(f"π_{'Tr' if kind == 'trap' else 'G'}^{iteration} ({r['run'].replace('/', ' ')}): goal "
                             f"{float(r['sample_goal_rate']):.2f}, trap {float(r['sample_trap_rate']):.2f}", fontsize=8)
            ax.set_xlabel("log2 sample size")
            ax.grid(alpha=0.3)
        axes[i, 0].set_ylabel(f"{kind}-reaching policy: cosine similarity")
    low = min((float(r["cosine"]) for r in rows), default=0.0)
    axes[0, 0].set_ylim(min(-0.2, low - 0.05), 1.05)       # shared: every panel, nothing cut
    # proxy artists, long handles, no markers: each entry shows its colour and its line style (solid: vs the
    # baseline's GT, dashed: vs MBB's GT), which a short handle with a marker on it hides
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], color=colour, ls=style, lw=1.8) for colour, style in STYLES.values()]
    axes[0, 0].legend(handles, [_pair_label(p) for p in STYLES], fontsize=7, handlelength=3.5)
    return fig
