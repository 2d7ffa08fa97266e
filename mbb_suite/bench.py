"""Benchmarks of the suite: ``python -m mbb_suite.bench [--only NAME ...] [--json PATH]``.

A registry of named benchmarks. Each is a function ``fn(opts) -> dict`` registered with
:func:`benchmark`; it prints a small table and returns a dict of plain numbers (and strings), which
``--json PATH`` writes together with the machine and library versions. Benchmarks *report*: a
missed target prints ``MISS`` but never fails the process (the exit status is non-zero only when a
benchmark itself crashes or an unknown name is asked for).

Benchmarks: ``env`` (env steps/s of the six tasks against the physics-only cost of the same model;
HalfCheetah-v5 as a reference number), ``car-physics-step`` (the v1 and v0 cars at other MuJoCo steps:
speed and drift from the finest step), ``vi`` (value-iteration solve times; ``--vi-quick`` only the car
default grid, ``--vi-no-quadrotor`` skips the 6-D solve) and ``ppo`` (seconds per 1K car env steps of
MBB-PPO vs plain SB3 PPO vs our baseline arm, one torch thread; ``--ppo-iters`` iterations per repeat)
and ``cell_overhead`` (a whole car training cell, ``runner.train`` with its default evaluations,
checkpoints, CSV rows and ghost V^pi, against bare PPO of the same steps, baseline and vi-fixed at
lambda 0.95, with the extra seconds broken down by component; ``--cell-steps`` steps per run,
``--cell-repeats`` interleaved bare/cell pairs, ``--cell-set KEY=VALUE`` changes a cell setting,
e.g. ``replay_every=50`` for Rerun recordings or ``ghost_critic=false``).
``vi`` and ``ppo`` time whole solves / PPO iterations (interleaved repeats, best-of) and
``cell_overhead`` whole runs (interleaved pairs, median ratio) instead of :func:`measure`'s step loops.

Timing discipline (shared by every benchmark through :func:`measure`): ``time.perf_counter``, a
warm-up that also calibrates the number of steps, then ``--repeats`` timed runs of about
``--seconds`` each, interleaved across the loops of one benchmark so that slow drifts of the machine
hit every loop alike; the best run is the headline number (the median is kept in the JSON). Everything
runs in this one thread (MuJoCo's ``mj_step`` is single-threaded); other load on the machine shows
up as noise, so compare numbers of one run, not across machines.

Adding a benchmark::

    @benchmark("name", "one line of what it measures")
    def _bench_name(opts: Options) -> dict:
        ...
        return {"some_rate": 123.0}
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import platform
import statistics
import sys
import time
import traceback
import types
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

__all__ = ["Options", "Loop", "BENCHMARKS", "benchmark", "measure", "busy_warning", "run", "main"]


# --- registry -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Options:
    seconds: float = 1.5      # length of one timed repeat of one loop
    repeats: int = 3
    warmup: float = 0.3       # seconds of warm-up (and step-count calibration) per loop
    seed: int = 0
    vi_quick: bool = False    # vi: only the car default grid
    vi_no_quadrotor: bool = False   # vi: skip the quadrotor 6-D solve
    ppo_iters: int = 3        # ppo: PPO iterations (n_steps each) per timed repeat
    cell_steps: int = 20480   # cell_overhead: env steps of each bare / cell run
    cell_repeats: int = 1     # cell_overhead: interleaved (bare, cell) pairs per variant
    cell_set: tuple[str, ...] = ()   # cell_overhead: RunConfig fields of the cell, "KEY=VALUE" (TOML values)


@dataclass(frozen=True)
class _Entry:
    fn: Callable[[Options], dict]
    help: str


BENCHMARKS: dict[str, _Entry] = {}


def benchmark(name: str, help: str = ""):
    """Register ``fn(opts) -> dict`` as benchmark ``name`` (selectable with ``--only name``)."""
    def register(fn: Callable[[Options], dict]):
        if name in BENCHMARKS:
            raise ValueError(f"benchmark {name!r} registered twice")
        BENCHMARKS[name] = _Entry(fn, help or (fn.__doc__ or "").strip().splitlines()[0])
        return fn
    return register


# --- timing ---------------------------------------------------------------------------------------

@dataclass
class Loop:
    """A timed loop: ``run(inputs)`` performs ``len(inputs)`` steps and returns how many resets it did.

    ``inputs(n)`` pre-generates the per-step inputs (random actions) outside the timed region.
    """

    name: str
    run: Callable[[np.ndarray], int]
    inputs: Callable[[int], np.ndarray]


def measure(loops: list[Loop], opts: Options) -> dict[str, dict[str, Any]]:
    """Steps/s of each loop: warm-up + calibration, then ``opts.repeats`` interleaved timed runs."""
    plans = {}
    for loop in loops:
        chunk, steps, t0 = loop.inputs(64), 0, time.perf_counter()
        while True:
            loop.run(chunk)
            steps += len(chunk)
            elapsed = time.perf_counter() - t0
            if elapsed >= opts.warmup:
                break
        n = max(200, int(steps / elapsed * opts.seconds))
        plans[loop.name] = (loop, loop.inputs(n))
    runs: dict[str, list[tuple[float, int, float]]] = {name: [] for name in plans}
    for _ in range(opts.repeats):
        for name, (loop, inputs) in plans.items():
            c0, t0 = time.process_time(), time.perf_counter()
            resets = loop.run(inputs)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            runs[name].append((len(inputs) / wall, resets, cpu / wall))
    out = {}
    for name, rs in runs.items():
        rates = [r for r, _, _ in rs]
        n = len(plans[name][1])
        best = max(range(len(rs)), key=lambda i: rates[i])
        out[name] = {"best": rates[best], "median": statistics.median(rates), "all": rates, "steps": n,
                     "resets_per_1k": 1000.0 * statistics.mean(k for _, k, _ in rs) / n,
                     # CPU time / wall time of the best run: well below 1 means the machine was busy
                     "cpu_share_best": rs[best][2], "cpu_share_all": [c for _, _, c in rs]}
    return out


def busy_warning(rates: dict[str, dict[str, Any]], threshold: float = 0.95) -> str | None:
    """A warning naming the loops whose best run got less than ``threshold`` of a CPU (others ran too)."""
    busy = {k: v["cpu_share_best"] for k, v in rates.items() if v["cpu_share_best"] < threshold}
    if not busy:
        return None
    return ("warning: the machine was busy, these loops got less than a full CPU in their best run "
            "(rates are low and ratios noisy): " + ", ".join(f"{k} {v:.0%}" for k, v in busy.items()))


def _fmt_rate(x: float | None) -> str:
    return "n/a" if x is None else f"{x:,.0f}"


def _verdict(value: float | None, target: float) -> str:
    if value is None:
        return "n/a"
    return f"{value:.2f} {'PASS' if value >= target else 'MISS'}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


# --- env benchmark --------------------------------------------------------------------------------

# Target (design decision D10): every task's env steps/s >= 0.7 x the physics-only steps/s of the same
# model (frame_skip x mj_step + one mj_multiRay): the env's Python costs at most 3/7 of its physics. The
# earlier "car env >= 2 x HalfCheetah-v5" target is retired (D10): HalfCheetah-v5 is a reference number.
ENV_TARGET_PHYSICS_RATIO = 0.7


def _env_loop(name: str, env, seed: int) -> Loop:
    """Random actions through ``env.step``, resetting on termination/truncation inside the loop."""
    env.reset(seed=seed)
    rng = np.random.default_rng(seed)
    low, high = env.action_space.low, env.action_space.high
    step, reset = env.step, env.reset

    def run(actions: np.ndarray) -> int:
        resets = 0
        for a in actions:
            _, _, terminated, truncated, _ = step(a)
            if terminated or truncated:
                reset()
                resets += 1
        return resets

    return Loop(name, run, lambda n: rng.uniform(low, high, (n, *low.shape)).astype(env.action_space.dtype))


def _physics_loop(name: str, env, seed: int, reset_every: int = 100) -> Loop:
    """The physics-only cost of one step of an MBB env: ``frame_skip`` x ``mj_step`` + one ``mj_multiRay``.

    Runs on the env's own model/data from a valid start state, with random in-range controls. The
    start state is restored every ``reset_every`` steps and whenever the robot touches a hazard (the
    env ends the episode there too): a quadrotor left lying on the ground or pressed into a wall has
    ~5 contacts and costs ~2.5x the physics of free flight, which would flatter the env's ratio.
    The check is one read of the ``hazard`` sensor per step.
    """
    import mujoco
    from mbb_suite import scene

    env.reset(seed=seed)
    m, d = env.model, env.data
    qpos0, qvel0 = d.qpos.copy(), d.qvel.copy()
    fs = env._frame_skip
    n_rays = env._n_rays
    vec = env.ray_directions().ravel()                # the fan at the start pose
    origin = d.site_xpos[env._lidar_site]             # a view: follows the robot
    geom, dist = np.zeros(n_rays, dtype=np.int32), np.zeros(n_rays)
    cutoff = env.task.max_range
    rng = np.random.default_rng(seed)
    lo, hi = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
    limited = m.actuator_ctrllimited.astype(bool)
    if not limited.all():
        raise RuntimeError(f"{name}: actuators without ctrlrange; the physics loop needs in-range controls")
    sensordata, adr = d.sensordata, env._hazard_adr
    counter = [0]

    def run(ctrls: np.ndarray) -> int:
        resets, k = 0, counter[0]
        step, ray, ctrl = mujoco.mj_step, mujoco.mj_multiRay, d.ctrl
        for c in ctrls:
            ctrl[:] = c
            for _ in range(fs):
                step(m, d)
            ray(m, d, origin, vec, scene.RAY_GROUPS, 1, -1, geom, dist, None, n_rays, cutoff)
            k += 1
            if k >= reset_every or sensordata[adr] > 0:
                mujoco.mj_resetData(m, d)
                d.qpos[:] = qpos0
                d.qvel[:] = qvel0
                resets, k = resets + 1, 0
        counter[0] = k
        return resets

    return Loop(name, run, lambda n: rng.uniform(lo, hi, (n, len(lo))))


def _cheetah_physics_loop(name: str, env, seed: int) -> Loop:
    """HalfCheetah-v5's own physics per step: ``frame_skip`` x ``mj_step`` + ``mj_rnePostConstraint``."""
    import mujoco

    u = env.unwrapped
    m, d, fs = u.model, u.data, u.frame_skip
    lo, hi = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
    rng = np.random.default_rng(seed)

    def run(ctrls: np.ndarray) -> int:
        step, ctrl = mujoco.mj_step, d.ctrl
        for c in ctrls:
            ctrl[:] = c
            for _ in range(fs):
                step(m, d)
            mujoco.mj_rnePostConstraint(m, d)
        return 0

    return Loop(name, run, lambda n: rng.uniform(lo, hi, (n, len(lo))))


class _MissingModule(types.ModuleType):
    """Stand-in for an optional module that is imported but not used on the stepping path."""

    def __getattr__(self, attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        raise ImportError(f"{self.__name__} is not installed (stubbed by mbb_suite.bench; only {attr!r} was asked for)")


def _report_notes(result: dict, rates: dict, cheetah_note: str) -> None:
    """Print the HalfCheetah note and the busy-machine warning; keep the warning in ``result``."""
    if cheetah_note:
        print(f"note: {cheetah_note}")
    result["busy_warning"] = busy_warning(rates)
    if result["busy_warning"]:
        print(result["busy_warning"])


def _make_half_cheetah():
    """``(env, note)``: ``gym.make("HalfCheetah-v5")``, or ``(None, why)`` when it cannot be built.

    Gymnasium 1.x imports ``imageio`` in ``gymnasium.envs.mujoco.mujoco_rendering`` but uses it only to
    save rendered frames to disk. If ``imageio`` is not installed, the benchmark does not install it:
    it reports that and puts a stub in ``sys.modules`` (raising ``ImportError`` on any use), so the
    stepping path, which never touches it, can still be timed.
    """
    import gymnasium as gym

    notes = []
    for _ in range(3):
        try:
            return gym.make("HalfCheetah-v5"), "; ".join(notes)
        except ModuleNotFoundError as exc:
            if exc.name == "imageio" and "imageio" not in sys.modules:
                notes.append("imageio is not installed (gymnasium imports it for saving rendered frames only): "
                             "stubbed for this run, stepping does not use it")
                sys.modules["imageio"] = _MissingModule("imageio")
                for mod in [k for k in sys.modules if k.startswith("gymnasium.envs.mujoco")]:
                    del sys.modules[mod]
                continue
            return None, f"HalfCheetah-v5 needs the missing package {exc.name!r} (not installed)"
        except Exception as exc:   # noqa: BLE001 - report, don't crash the benchmark
            return None, f"HalfCheetah-v5 could not be made: {type(exc).__name__}: {exc}"
    return None, "HalfCheetah-v5 could not be made"


@benchmark("env", "env steps/s of every task (unwrapped, gym.make) vs the physics-only cost of its model")
def _bench_env(opts: Options) -> dict:
    import gymnasium as gym
    import mujoco

    from mbb_suite import envs

    tasks = list(envs.ENV_IDS)
    loops, keep = [], []
    for i, task in enumerate(tasks):
        seed = opts.seed + i
        raw = envs.make(task)
        wrapped = gym.make(envs.ENV_IDS[task])
        ref = envs.make(task)                       # separate model/data for the physics-only loop
        keep += [raw, wrapped, ref]
        loops += [_env_loop(f"{task}/unwrapped", raw, seed), _env_loop(f"{task}/gym.make", wrapped, seed),
                  _physics_loop(f"{task}/physics", ref, seed)]
    cheetah, cheetah_note = _make_half_cheetah()
    if cheetah is not None:
        loops += [_env_loop("HalfCheetah-v5/gym.make", cheetah, opts.seed),
                  _cheetah_physics_loop("HalfCheetah-v5/physics", cheetah, opts.seed)]

    rates = measure(loops, opts)
    best = {k: v["best"] for k, v in rates.items()}

    cheetah_rate = best.get("HalfCheetah-v5/gym.make")
    result: dict[str, Any] = {"timing": rates, "tasks": {}, "half_cheetah_note": cheetah_note,
                              "half_cheetah_steps_per_s": cheetah_rate,
                              "half_cheetah_physics_steps_per_s": best.get("HalfCheetah-v5/physics"),
                              "targets": {"env_over_physics": ENV_TARGET_PHYSICS_RATIO}}
    rows = []
    for task, raw in zip(tasks, keep[0::3]):
        u, g, p = best[f"{task}/unwrapped"], best[f"{task}/gym.make"], best[f"{task}/physics"]
        r = {"env_id": envs.ENV_IDS[task], "frame_skip": raw._frame_skip,
             "physics_timestep": float(raw.model.opt.timestep),
             "unwrapped_steps_per_s": u, "gym_make_steps_per_s": g, "physics_steps_per_s": p,
             "unwrapped_over_physics": u / p, "gym_make_over_physics": g / p,
             "overhead_us_per_step": 1e6 * (1 / g - 1 / p),
             "resets_per_1k_steps": rates[f"{task}/gym.make"]["resets_per_1k"],
             "over_half_cheetah": g / cheetah_rate if cheetah_rate else None}
        r["pass"] = min(r["unwrapped_over_physics"], r["gym_make_over_physics"]) >= ENV_TARGET_PHYSICS_RATIO
        result["tasks"][task] = r
        rows.append([r["env_id"], str(r["frame_skip"]), f"{1e3 * r['physics_timestep']:g}", _fmt_rate(u),
                     _fmt_rate(g), _fmt_rate(p),
                     _verdict(r["unwrapped_over_physics"], ENV_TARGET_PHYSICS_RATIO),
                     _verdict(r["gym_make_over_physics"], ENV_TARGET_PHYSICS_RATIO),
                     f"{r['overhead_us_per_step']:.1f}", f"{r['resets_per_1k_steps']:.1f}",
                     f"{r['over_half_cheetah']:.2f}" if cheetah_rate else "n/a"])
    if cheetah_rate:
        cp = best["HalfCheetah-v5/physics"]
        rows.append(["HalfCheetah-v5", str(cheetah.unwrapped.frame_skip), f"{1e3 * cheetah.unwrapped.model.opt.timestep:g}",
                     "-", _fmt_rate(cheetah_rate), _fmt_rate(cp), "-", f"{cheetah_rate / cp:.2f} (ref)",
                     f"{1e6 * (1 / cheetah_rate - 1 / cp):.1f}",
                     f"{rates['HalfCheetah-v5/gym.make']['resets_per_1k']:.1f}", "1.00"])
    result["pass"] = all(r["pass"] for r in result["tasks"].values())
    print(f"env steps/s, best of {opts.repeats} x ~{opts.seconds:g} s (random actions; resets on termination are "
          f"inside the timed loop, as in training; mujoco {mujoco.__version__}, gymnasium {gym.__version__})")
    print(_table(["env", "fskip", "step_ms", "unwrapped/s", "gym.make/s", "physics/s",
                  f"unwr/phys>={ENV_TARGET_PHYSICS_RATIO}", f"gym/phys>={ENV_TARGET_PHYSICS_RATIO}",
                  "overhead_us", "resets/1k", "vs_cheetah"], rows))
    print("physics/s = frame_skip x mj_step + 1 mj_multiRay (8 rays) on the env's own model "
          "(HalfCheetah: 5 x mj_step + mj_rnePostConstraint); overhead_us = 1/gym.make - 1/physics; "
          "vs_cheetah = gym.make steps/s over HalfCheetah-v5's (a reference number, no target: D10)")
    failed = [r["env_id"] for r in result["tasks"].values() if not r["pass"]]
    print(f"target env/physics >= {ENV_TARGET_PHYSICS_RATIO} for every task (unwrapped and gym.make): "
          + ("PASS" if not failed else f"MISS ({', '.join(failed)})"))
    _report_notes(result, rates, cheetah_note)
    for env in keep + ([cheetah] if cheetah is not None else []):
        env.close()
    return result


# --- car physics step ------------------------------------------------------------------------------

# s; per car task, the first (finest) step is the drift reference. The tasks' own steps: car (v1,
# velocity base) 10 ms, car_v0 (wheel contacts) 2.5 ms.
CAR_PHYSICS_STEPS = {"car": (0.001, 0.0025, 0.005, 0.01, 0.025, 0.05),
                     "car_v0": (0.0025, 0.005, 0.01, 0.025, 0.05)}


def _car_with_physics_step(task_name: str, timestep: float):
    """The car env of ``task_name`` with ``[timing] physics_timestep`` overridden."""
    from mbb_suite import envs, task as task_lib

    return envs.make(task_lib.load(task_name, [f"timing.physics_timestep={timestep!r}"]))


def _car_open_loop(env, seed: int, n_sequences: int = 16, seconds: float = 1.5):
    """Final (x, y) of piecewise-constant random command sequences from fixed starts, and the largest
    chassis height change (hopping / sinking into the floor; None for the velocity base, whose height
    is fixed) seen on the way."""
    rng = np.random.default_rng(seed)
    starts = ([-3.5, -3.5, 0.8], [-1.0, -1.0, 0.0], [-3.0, 3.0, -1.0], [3.0, -3.0, 2.0])
    steps = round(seconds / env.task.dt)
    free_joint = env.task.options["base"] == "wheels"          # qpos[2] is the chassis height
    finals, hop = [], 0.0
    for k in range(n_sequences):
        commands = np.repeat(rng.uniform(-1, 1, (6, 2)), -(-steps // 6), axis=0)[:steps]
        env.reset(options={"state": starts[k % len(starts)]})
        z0 = float(env.data.qpos[2])
        for a in commands:
            _, _, terminated, _, info = env.step(a)
            if free_joint:
                hop = max(hop, abs(float(env.data.qpos[2]) - z0))
            if terminated:
                break
        finals.append(None if terminated else info["state"][:2].copy())
    return finals, (hop if free_joint else None)


@benchmark("car-physics-step", "the v1 and v0 cars at other MuJoCo steps: steps/s and drift from the finest step")
def _bench_car_physics_step(opts: Options) -> dict:
    """Each car env (unwrapped) at several MuJoCo steps, with how far its open-loop trajectories move
    from the finest step's; HalfCheetah-v5 in the same run as a reference number."""
    cars = {(name, ts): _car_with_physics_step(name, ts) for name, steps in CAR_PHYSICS_STEPS.items() for ts in steps}
    loops = [_env_loop(f"{name}@{ts:g}", env, opts.seed) for (name, ts), env in cars.items()]
    cheetah, cheetah_note = _make_half_cheetah()
    if cheetah is not None:
        loops.append(_env_loop("HalfCheetah-v5/gym.make", cheetah, opts.seed))
    rates = measure(loops, opts)
    cheetah_rate = rates["HalfCheetah-v5/gym.make"]["best"] if cheetah is not None else None

    from mbb_suite import task as task_lib

    result: dict[str, Any] = {"timing": rates, "half_cheetah_steps_per_s": cheetah_rate,
                              "half_cheetah_note": cheetah_note, "tasks": {}}
    rows = []
    for name, steps in CAR_PHYSICS_STEPS.items():
        default = task_lib.load(name).physics_timestep
        reference, _ = _car_open_loop(cars[(name, steps[0])], opts.seed)
        result["tasks"][name] = {"default_physics_timestep": default, "steps": {}}
        for ts in steps:
            env = cars[(name, ts)]
            finals, hop = _car_open_loop(env, opts.seed)
            errors = [float(np.linalg.norm(f - r)) for f, r in zip(finals, reference) if f is not None and r is not None]
            rate = rates[f"{name}@{ts:g}"]["best"]
            r = {"physics_timestep": ts, "frame_skip": env._frame_skip, "steps_per_s": rate,
                 "over_half_cheetah": rate / cheetah_rate if cheetah_rate else None,
                 "mean_drift_m": float(np.mean(errors)), "max_drift_m": float(np.max(errors)),
                 "sequences": len(errors), "max_height_change_mm": None if hop is None else 1e3 * hop}
            result["tasks"][name]["steps"][f"{ts:g}"] = r
            rows.append([name + (" (task)" if ts == default else ""), f"{1e3 * ts:g}", str(r["frame_skip"]),
                         _fmt_rate(rate), f"{r['over_half_cheetah']:.2f}" if cheetah_rate else "n/a",
                         f"{r['mean_drift_m']:.4f}", f"{r['max_drift_m']:.4f}", str(len(errors)),
                         "-" if hop is None else f"{1e3 * hop:.1f}"])
    for env in cars.values():
        env.close()
    if cheetah is not None:
        cheetah.close()
    print(f"car envs (unwrapped) at other MuJoCo steps, best of {opts.repeats} x ~{opts.seconds:g} s; drift = "
          f"|final (x, y) - the finest step's| after 1.5 s of the same random piecewise-constant commands (over "
          f"the n of 16 sequences that stay collision-free in both); height change = largest |chassis z - z at "
          f"rest| (hopping, sinking into the floor; the velocity base has a fixed height)")
    print(_table(["task", "step_ms", "fskip", "steps/s", "vs_cheetah", "mean_drift_m", "max_drift_m", "n",
                  "height_mm"], rows))
    _report_notes(result, rates, cheetah_note)
    return result


# --- vi benchmark ---------------------------------------------------------------------------------

VI_TARGETS = {"car default": 2.0, "car 101x101x72": 60.0, "quadrotor default": 600.0}   # s, total solve
VI_STRETCH = {"quadrotor default": 120.0}


def _vi_case(task: str, grid_size, gamma: float) -> dict[str, Any]:
    """One full :func:`mbb_suite.vi.solve` (tables + sweeps + final residual) with wall and CPU time."""
    from mbb_suite import vi

    c0, t0 = time.process_time(), time.perf_counter()
    result = vi.solve(task, gamma, grid_size=grid_size, progress=False)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    m, sweeps = result.metadata, result.history[:, 2]
    settings = vi.read_settings(task, grid_size)
    return {"grid": list(result.grid.size), "nodes": result.grid.n_nodes,
            "free_nodes": int((result.events == vi.NONE).sum()), "actions": len(settings.action_grid()),
            "table_seconds": float(m["table_seconds"]), "sweeps": int(m["sweeps"]),
            "sweep_seconds_mean": float(sweeps.mean()) if len(sweeps) else 0.0,
            "sweep_seconds_median": float(np.median(sweeps)) if len(sweeps) else 0.0,
            "sweeps_seconds": float(sweeps.sum()),
            "other_seconds": float(m["seconds"] - m["table_seconds"] - sweeps.sum()),   # final residual(s)
            "solve_seconds": float(m["seconds"]), "wall_seconds": wall, "cpu_share": cpu / wall,
            "converged": bool(m["converged"]), "residual": float(m["residual"])}


@benchmark("vi", "value-iteration solve time: car default grid, car 101x101x72, quadrotor 6-D default grid")
def _bench_vi(opts: Options) -> dict:
    import numba

    from mbb_suite import vi

    gamma = vi.DEFAULT_GAMMA
    cases = [("car default", "car", None, opts.repeats)]
    if not opts.vi_quick:
        cases.append(("car 101x101x72", "car", (101, 101, 72), 1))
        if not opts.vi_no_quadrotor:
            cases.append(("quadrotor default", "quadrotor", None, 1))
    # warm-up: a tiny solve per robot compiles (or loads from numba's cache) every kernel it will use
    warm = {}
    for task, size in (("car", (5, 5, 4)), ("quadrotor", (5, 5, 5, 5, 5, 5))):
        if any(t == task for _, t, _, _ in cases):
            t0 = time.perf_counter()
            vi.solve(task, gamma, grid_size=size, progress=False, max_sweeps=2)
            warm[task] = time.perf_counter() - t0
    result: dict[str, Any] = {"gamma": gamma, "warmup_seconds": warm, "targets": VI_TARGETS,
                              "stretch_targets": VI_STRETCH, "cases": {}}
    rows = []
    for label, task, size, repeats in cases:
        runs = [_vi_case(task, size, gamma) for _ in range(repeats)]
        best = min(runs, key=lambda r: r["wall_seconds"])
        best["all_wall_seconds"] = [r["wall_seconds"] for r in runs]
        target, stretch = VI_TARGETS[label], VI_STRETCH.get(label)
        best["target_seconds"], best["pass"] = target, best["wall_seconds"] <= target
        verdict = f"{'PASS' if best['pass'] else 'MISS'} (<= {target:g} s)"
        if stretch is not None:
            best["stretch_seconds"], best["stretch_pass"] = stretch, best["wall_seconds"] <= stretch
            verdict += f", stretch {'PASS' if best['stretch_pass'] else 'MISS'} (<= {stretch:g} s)"
        result["cases"][label] = best
        rows.append([label, "x".join(map(str, best["grid"])), f"{best['free_nodes']:,}", str(best["actions"]),
                     f"{best['table_seconds']:.2f}", str(best["sweeps"]), f"{1e3 * best['sweep_seconds_mean']:.1f}",
                     f"{best['sweeps_seconds']:.2f}", f"{best['other_seconds']:.2f}", f"{best['wall_seconds']:.2f}",
                     f"{best['cpu_share']:.0%}", "yes" if best["converged"] else "NO", verdict])
        print(f"  {label}: {best['wall_seconds']:.2f} s", flush=True)
    print(f"value iteration (gamma {gamma}, numba {numba.__version__}; car default best of {opts.repeats}, "
          f"others one run; times in s)")
    print(_table(["case", "grid", "free nodes", "acts", "tables", "sweeps", "ms/sweep", "sweeps_s", "resid_s",
                  "total", "cpu", "conv", "target"], rows))
    print("warm-up (numba compile or cache load, tiny solve): "
          + ", ".join(f"{k} {v:.2f} s" for k, v in warm.items())
          + "; total = wall of vi.solve (tables + sweeps + final Bellman residual); cpu = CPU/wall of it")
    busy = {k: {"cpu_share_best": v["cpu_share"]} for k, v in result["cases"].items()}
    warning = busy_warning(busy)
    result["busy_warning"] = warning
    if warning:
        print(warning)
    return result


# --- ppo benchmark --------------------------------------------------------------------------------

PPO_TARGET_RATIO = 1.1        # MBB-PPO wall time per step <= 1.1 x plain SB3 PPO's


def _timed_ppo(model):
    """Wrap ``model.collect_rollouts`` and ``model.train`` (instance attributes, so SB3's ``learn``
    calls the wrappers) to accumulate their wall seconds in the returned dict."""
    acc = {"collect": 0.0, "train": 0.0}

    def timed(fn, key):
        def wrapper(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                acc[key] += time.perf_counter() - t0
        return wrapper

    model.collect_rollouts = timed(model.collect_rollouts, "collect")
    model.train = timed(model.train, "train")
    return acc


@benchmark("ppo", "wall time per 1K env steps on the car: MBB-PPO (vi-fixed) vs plain SB3 PPO vs our baseline")
def _bench_ppo(opts: Options) -> dict:
    import stable_baselines3 as sb3
    import torch
    from stable_baselines3.common.monitor import Monitor

    from mbb_suite import envs, task as task_lib
    from mbb_suite.experiments import runner

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        task = task_lib.load("car")
        env_id = envs.ENV_IDS["car"]
        hyper = runner.hyperparameters("ppo", env_id)
        n_steps = int(hyper["n_steps"])

        def env():
            e = Monitor(envs.make(task))
            e.reset(seed=opts.seed)
            e.action_space.seed(opts.seed)
            return e

        plain_kwargs = {k: v for k, v in hyper.items() if k not in ("n_envs", "n_timesteps", "policy", "policy_kwargs")}
        models = {
            "plain SB3 PPO": sb3.PPO(hyper["policy"], env(), policy_kwargs=runner._policy_kwargs(hyper["policy_kwargs"]),
                                     seed=opts.seed, device="cpu", verbose=0, **plain_kwargs),
            "MBB-PPO vi-fixed": runner.build_model(runner.RunConfig(task="car", variant="vi-fixed", seed=opts.seed,
                                                                    ghost_critic=False), task, env()),
            "MBB-PPO vi-fixed + ghost V^pi": runner.build_model(
                runner.RunConfig(task="car", variant="vi-fixed", seed=opts.seed), task, env()),
            "ours baseline": runner.build_model(runner.RunConfig(task="car", variant="baseline", seed=opts.seed),
                                                task, env()),
        }
        iters = opts.ppo_iters
        accs = {name: _timed_ppo(m) for name, m in models.items()}
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in models}
        for name, m in models.items():                      # warm-up: one iteration each
            m.learn(total_timesteps=n_steps, reset_num_timesteps=True)
        for _ in range(opts.repeats):                       # interleaved repeats of `iters` iterations
            for name, m in models.items():
                acc = accs[name]
                acc["collect"] = acc["train"] = 0.0
                t_before = m.num_timesteps
                c0, t0 = time.process_time(), time.perf_counter()
                m.learn(total_timesteps=iters * n_steps, reset_num_timesteps=False)
                wall, cpu = time.perf_counter() - t0, time.process_time() - c0
                k = (m.num_timesteps - t_before) / 1000.0
                runs[name].append({"s_per_1k": wall / k, "collect_s_per_1k": acc["collect"] / k,
                                   "train_s_per_1k": acc["train"] / k, "cpu_share": cpu / wall})
        out: dict[str, Any] = {"n_steps": n_steps, "iterations_per_repeat": iters, "repeats": opts.repeats,
                               "torch_threads": 1, "target_mbb_over_plain": PPO_TARGET_RATIO, "arms": {}}
        for name, rs in runs.items():
            best = min(rs, key=lambda r: r["s_per_1k"])
            out["arms"][name] = {**best, "median_s_per_1k": statistics.median(r["s_per_1k"] for r in rs),
                                 "all_s_per_1k": [r["s_per_1k"] for r in rs],
                                 "cpu_share_best": best["cpu_share"],
                                 "projected_300k_hours": best["s_per_1k"] * 300 / 3600}
        plain = out["arms"]["plain SB3 PPO"]["s_per_1k"]
        rows = []
        for name, a in out["arms"].items():
            a["over_plain"] = a["s_per_1k"] / plain
            rows.append([name, f"{a['s_per_1k']:.3f}", f"{a['median_s_per_1k']:.3f}", f"{a['collect_s_per_1k']:.3f}",
                         f"{a['train_s_per_1k']:.3f}", f"{a['over_plain']:.2f}", f"{a['cpu_share']:.0%}",
                         f"{a['projected_300k_hours'] * 60:.1f} min"])
        ratio = out["arms"]["MBB-PPO vi-fixed"]["over_plain"]
        out["mbb_over_plain"], out["pass"] = ratio, ratio <= PPO_TARGET_RATIO
        out["baseline_over_plain"] = out["arms"]["ours baseline"]["over_plain"]
        print(f"PPO on {env_id}: seconds per 1K env steps, best of {opts.repeats} interleaved repeats x {iters} "
              f"iterations x {n_steps} steps (after 1 warm-up iteration); torch 1 thread, torch {torch.__version__}, "
              f"SB3 {sb3.__version__}")
        print(_table(["arm", "s/1k best", "s/1k median", "collect", "train", "vs plain", "cpu", "300K steps"], rows))
        print(f"MBB/plain = {ratio:.2f} {'PASS' if out['pass'] else 'MISS'} (target <= {PPO_TARGET_RATIO}); "
              f"ours-baseline/plain = {out['baseline_over_plain']:.2f}. collect = collect_rollouts (env steps + "
              "policy/value forward + GAE), train = PPO epochs; 300K steps = projected wall of a 300K-step car run "
              "on one core from the best repeat (excludes mbb-suite train's evaluations and checkpoints)")
        warning = busy_warning(out["arms"])
        out["busy_warning"] = warning
        if warning:
            print(warning)
        return out
    finally:
        torch.set_num_threads(threads)


# --- cell overhead benchmark ----------------------------------------------------------------------

CELL_TARGET_RATIO = 1.2       # a training cell's wall time <= 1.2 x bare PPO's for the same steps
CELL_VARIANTS = (("baseline", 0.95), ("vi-fixed", 0.95))
CELL_PROJECTED_STEPS = 300_000   # the paper's budget, for the projected minutes and per-cell seconds


class _Timers:
    """Wall and CPU seconds and call counts of patched functions; :meth:`wrap` patches, :meth:`restore`
    undoes. A wrapper costs about a microsecond (``perf_counter`` + ``process_time``), so the benchmark
    times the runs with the wrappers on (bare and cell alike)."""

    _ABSENT = object()

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.eval_steps = 0
        self._undo: list[tuple[Any, str, Any]] = []

    def reset(self) -> None:
        self.seconds, self.cpu, self.calls, self.eval_steps = {}, {}, {}, 0

    def _add(self, key: str, seconds: float, cpu: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds
        self.cpu[key] = self.cpu.get(key, 0.0) + cpu
        self.calls[key] = self.calls.get(key, 0) + 1

    def wrap(self, owner, attr: str, key: str, count_predicts: bool = False) -> None:
        fn = getattr(owner, attr)
        timers = self

        def wrapper(*args, **kwargs):
            model = args[0] if count_predicts else None
            if model is not None:   # evaluate(model, ...): count its env steps (one predict per step)
                predict = model.predict

                def counted(*a, **k):
                    timers.eval_steps += 1
                    return predict(*a, **k)
                model.predict = counted
            c0, t0 = time.process_time(), time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                timers._add(key, time.perf_counter() - t0, time.process_time() - c0)
                if model is not None:
                    del model.predict

        self._undo.append((owner, attr, owner.__dict__.get(attr, self._ABSENT)))
        setattr(owner, attr, wrapper)

    def restore(self) -> None:
        for owner, attr, original in reversed(self._undo):
            if original is self._ABSENT:
                delattr(owner, attr)
            else:
                setattr(owner, attr, original)
        self._undo.clear()


def _cell_timers():
    from mbb_suite.experiments import runner
    from mbb_suite.rl.ppo import MBBPPO

    timers = _Timers()
    timers.wrap(MBBPPO, "learn", "learn")
    timers.wrap(MBBPPO, "collect_rollouts", "collect")        # includes the callback: rows, evals, checkpoints
    timers.wrap(MBBPPO, "train", "train")                     # includes the ghost fit
    timers.wrap(MBBPPO, "_train_ghost", "ghost")
    timers.wrap(runner, "evaluate", "evaluate", count_predicts=True)
    timers.wrap(runner._Progress, "_on_step", "on_step")     # every env step; includes rows
    timers.wrap(runner._Progress, "_write_row", "rows")      # includes evaluate
    timers.wrap(runner, "save_checkpoint", "checkpoint")
    timers.wrap(runner, "save_model", "save_model")
    timers.wrap(runner._Progress, "_record", "record")
    return timers


def _cell_run(cfg, bare: bool, timers: _Timers) -> dict[str, Any]:
    """One timed run: bare PPO (``build_model`` + ``learn``, no callback, no ghost) or the whole cell
    (``runner.train`` into ``cfg.out``)."""
    from mbb_suite.experiments import runner

    timers.reset()
    c0, t0 = time.process_time(), time.perf_counter()
    if bare:
        task = cfg.load_task()
        env = runner._make_env(task, cfg.seed)
        model = runner.build_model(dataclasses.replace(cfg, ghost_critic=False), task, env)
        model.set_logger(runner._quiet_logger())     # as the cell (SB3's default makes a $TMPDIR folder)
        model.learn(total_timesteps=cfg.timesteps)
        steps = model.num_timesteps
        env.close()
    else:
        run_dir = runner.train(cfg, progress="none")
        steps = int((run_dir / "DONE").read_text())
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"wall_s": wall, "cpu_s": cpu, "steps": steps, "steps_per_s": steps / wall,
            "steps_per_cpu_s": steps / cpu, "cpu_share": cpu / wall, "seconds": dict(timers.seconds),
            "cpu": dict(timers.cpu), "calls": dict(timers.calls), "eval_steps": timers.eval_steps}


def _cell_components(bare: dict, cell: dict, clock: str = "cpu") -> dict[str, dict[str, float]]:
    """The cell's extra seconds (``clock`` "cpu": CPU seconds of this process, "seconds": wall), by
    component (exclusive times), against the bare run."""
    total = "cpu_s" if clock == "cpu" else "wall_s"
    s, c = cell[clock], cell["calls"]
    get = lambda d, k: d.get(k, 0.0)   # noqa: E731
    parts = {
        "evaluate": (get(s, "evaluate"), c.get("evaluate", 0)),
        "ghost critic fit": (get(s, "ghost"), c.get("ghost", 0)),
        "checkpoint saves": (get(s, "checkpoint"), c.get("checkpoint", 0)),
        "CSV rows (excl. evaluate)": (get(s, "rows") - get(s, "evaluate"), c.get("rows", 0)),
        "per-step callback (excl. rows)": (get(s, "on_step") - get(s, "rows"), c.get("on_step", 0)),
        "recordings (Rerun)": (get(s, "record"), c.get("record", 0)),
        "final model.zip": (get(s, "save_model"), c.get("save_model", 0)),
        # train() before/after learn (lock, config.json with the V^M sha256, DONE) vs build_model + env
        "setup/teardown (excl. model.zip)": ((cell[total] - get(s, "learn") - get(s, "save_model"))
                                             - (bare[total] - get(bare[clock], "learn")), 1),
    }
    named = sum(v for v, _ in parts.values())
    parts["rest (PPO itself: noise)"] = (cell[total] - bare[total] - named, 0)
    return {k: {"seconds": v, "calls": n, "ms_per_call": 1e3 * v / n if n else None,
                "of_bare": v / bare[total]} for k, (v, n) in parts.items()}


def _projected_calls(component: str, cfg, n_steps: int, total: int) -> int | None:
    """How often a 300K cell (``total`` steps) with ``cfg``'s schedule calls a component (None: its
    cost scales with the steps)."""
    iterations = -(-total // n_steps)       # SB3 runs whole iterations: 293 for 300K
    steps = iterations * n_steps
    if component == "evaluate":
        return steps // cfg.eval_every
    if component == "checkpoint saves":
        return (steps - 1) // cfg.checkpoint_every    # the last one is replaced by model.zip (after learn)
    if component == "ghost critic fit":     # PPO MBB arms only
        return iterations if cfg.variant != "baseline" and cfg.wants_ghost else 0
    if component == "CSV rows (excl. evaluate)":
        return iterations
    if component == "recordings (Rerun)":   # iterations 0, N, 2N, ... and one of the trained policy
        return (len(range(0, iterations, cfg.replay_every)) + (iterations % cfg.replay_every != 0)
                if cfg.replay_every else 0)
    if component in ("final model.zip", "setup/teardown (excl. model.zip)"):
        return 1
    return None                              # the rest scales with the steps


CELL_FIXED_FIELDS = ("task", "task_set", "algo", "variant", "lam", "seed", "timesteps", "out")


def _cell_settings(texts) -> dict[str, Any]:
    """``["ghost_critic=false", "eval_every=20480"]`` -> RunConfig fields (TOML values; a bare word is a
    string); ValueError for a malformed item, an unknown field or one the benchmark fixes itself."""
    import tomllib

    from mbb_suite.experiments.runner import RunConfig

    fields = {f.name for f in dataclasses.fields(RunConfig)} - set(CELL_FIXED_FIELDS)
    out = {}
    for text in texts:
        key, sep, raw = (part.strip() for part in text.partition("="))
        if not sep or key not in fields:
            raise ValueError(f"--cell-set {text!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(fields))}")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        out[key] = tuple(value) if isinstance(value, list) else value
    return out


@benchmark("cell_overhead", "car PPO cell (runner.train: rows, evaluations, checkpoints, ghost V^pi) vs bare PPO")
def _bench_cell_overhead(opts: Options) -> dict:
    """Steps/s of ``runner.train`` (a cell at its default settings) against bare PPO
    (``build_model`` + ``learn``, no callback, no ghost critic) for the car's baseline and vi-fixed
    arms, with a breakdown of the difference."""
    import tempfile

    import torch

    from mbb_suite.experiments import runner

    n = opts.cell_steps
    settings = _cell_settings(opts.cell_set)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                 # as runner.train
    timers = _cell_timers()
    tmp = tempfile.TemporaryDirectory(prefix="mbb-bench-cell-")
    try:
        def cfg(variant: str, lam: float, out: str, **kw):
            return runner.RunConfig(task="car", variant=variant, lam=lam, seed=opts.seed, timesteps=n, out=out,
                                    **{**settings, **kw})

        # warm-up (imports, first MuJoCo compile, V^M load, first evaluate/save) outside the timings
        t0 = time.perf_counter()
        n_steps = int(runner.hyperparameters("ppo", runner._env_id(runner.task_lib.load("car")))["n_steps"])
        for variant, lam in CELL_VARIANTS:
            warm = runner.RunConfig(task="car", variant=variant, lam=lam, seed=opts.seed, timesteps=n_steps,
                                    out=os.path.join(tmp.name, "warmup"), eval_every=n_steps, eval_episodes=1,
                                    checkpoint_every=n_steps)
            _cell_run(warm, bare=False, timers=timers)
        warmup = time.perf_counter() - t0

        runs: dict[str, list[tuple[dict, dict]]] = {v: [] for v, _ in CELL_VARIANTS}
        for r in range(opts.cell_repeats):       # interleaved: bare, cell, bare, cell, ...
            for variant, lam in CELL_VARIANTS:
                bare = _cell_run(cfg(variant, lam, os.path.join(tmp.name, "bare")), bare=True, timers=timers)
                cell = _cell_run(cfg(variant, lam, os.path.join(tmp.name, f"cell{r}")), bare=False, timers=timers)
                runs[variant].append((bare, cell))
                print(f"  {variant} repeat {r + 1}/{opts.cell_repeats}: bare {bare['steps_per_s']:.0f} steps/s, "
                      f"cell {cell['steps_per_s']:.0f} steps/s, ratio wall {cell['wall_s'] / bare['wall_s']:.2f} "
                      f"CPU {cell['cpu_s'] / bare['cpu_s']:.2f}", flush=True)
        configs = {variant: cfg(variant, lam, tmp.name) for variant, lam in CELL_VARIANTS}
        defaults = configs["baseline"]
    finally:
        timers.restore()
        tmp.cleanup()
        torch.set_num_threads(threads)

    result: dict[str, Any] = {
        "task": "car", "steps": n, "repeats": opts.cell_repeats, "warmup_seconds": warmup,
        "target_cell_over_bare": CELL_TARGET_RATIO, "torch_threads": 1, "cell_set": settings,
        "cell_settings": {"eval_every": defaults.eval_every, "eval_episodes": defaults.eval_episodes,
                          "checkpoint_every": defaults.checkpoint_every, "replay_every": defaults.replay_every,
                          "replay_episodes": defaults.replay_episodes, "ghost_critic": defaults.wants_ghost},
        "variants": {}}
    rows, parts_rows = [], []
    for (variant, lam), pairs in zip(CELL_VARIANTS, runs.values()):
        ratios = [c["wall_s"] / b["wall_s"] for b, c in pairs]
        cpu_ratios = [c["cpu_s"] / b["cpu_s"] for b, c in pairs]
        mid = sorted(range(len(pairs)), key=lambda i: cpu_ratios[i])[(len(pairs) - 1) // 2]   # the median pair
        bare, cell = pairs[mid]
        comps = _cell_components(bare, cell, "cpu")
        bare_rate = statistics.median(b["steps_per_s"] for b, _ in pairs)
        cell_rate = statistics.median(c["steps_per_s"] for _, c in pairs)
        ratio, cpu_ratio = statistics.median(ratios), statistics.median(cpu_ratios)
        # 1 + the named components' extra CPU seconds / bare's, per pair: leaves out the run-to-run noise
        # of PPO's own work (the policies take identical steps in both runs; only their timing differs)
        estimates = [1.0 + sum(c["of_bare"] for k, c in _cell_components(b, c_, "cpu").items()
                               if not k.startswith("rest")) for b, c_ in pairs]
        estimate = statistics.median(estimates)
        shares = [x["cpu_share"] for pair in pairs for x in pair]
        v = {"lam": lam, "bare_steps_per_s": bare_rate, "cell_steps_per_s": cell_rate, "ratio": ratio,
             "ratios": ratios, "pass": ratio <= CELL_TARGET_RATIO,
             "cpu_ratio": cpu_ratio, "cpu_ratios": cpu_ratios, "cpu_pass": cpu_ratio <= CELL_TARGET_RATIO,
             "component_ratio": estimate, "component_ratios": estimates,
             "component_pass": estimate <= CELL_TARGET_RATIO,
             "bare_steps_per_cpu_s": statistics.median(b["steps_per_cpu_s"] for b, _ in pairs),
             "cell_steps_per_cpu_s": statistics.median(c["steps_per_cpu_s"] for _, c in pairs),
             "bare_steps_per_s_all": [b["steps_per_s"] for b, _ in pairs],
             "cell_steps_per_s_all": [c["steps_per_s"] for _, c in pairs],
             "cpu_share_best": max(shares), "cpu_share_all": shares,
             "projected_minutes_bare": CELL_PROJECTED_STEPS / bare_rate / 60,
             "projected_minutes_cell": CELL_PROJECTED_STEPS / cell_rate / 60,
             "median_pair": {"bare": bare, "cell": cell}, "components": comps,
             "eval_steps_per_evaluate": (cell["eval_steps"] / cell["calls"]["evaluate"]
                                         if cell["calls"].get("evaluate") else None)}
        projected_extra = 0.0                  # the 300K cell's extra CPU seconds
        for name, comp in comps.items():
            k = _projected_calls(name, configs[variant], n_steps, CELL_PROJECTED_STEPS)
            comp["projected_300k_calls"] = k
            if k is None:                      # scales with the steps
                comp["projected_300k_seconds"] = comp["seconds"] * CELL_PROJECTED_STEPS / n
            elif comp["calls"]:
                comp["projected_300k_seconds"] = comp["seconds"] / comp["calls"] * k
            else:                              # not called in this run: 0 if a 300K cell doesn't either
                comp["projected_300k_seconds"] = 0.0 if k == 0 else None
            projected_extra += comp["projected_300k_seconds"] or 0.0
            per = f"{comp['ms_per_call']:.1f}" if comp["ms_per_call"] is not None else "-"
            proj = ("n/a" if comp["projected_300k_seconds"] is None else f"{comp['projected_300k_seconds']:.0f} s")
            proj += f" ({k})" if k is not None else ""
            parts_rows.append([variant, name, f"{comp['seconds']:.2f}", str(comp["calls"]) if comp["calls"] else "-",
                               per, f"{comp['of_bare']:+.3f}", proj])
        bare_300k = bare["cpu_s"] * CELL_PROJECTED_STEPS / n
        unknown = any(c["projected_300k_seconds"] is None for c in comps.values())   # not called at this N
        v["projected_300k_cpu_ratio"] = None if unknown else (bare_300k + projected_extra) / bare_300k
        parts_rows.append([variant, "= cell/bare (CPU)", f"{cell['cpu_s'] - bare['cpu_s']:.2f}", "", "",
                           f"{cell['cpu_s'] / bare['cpu_s']:.3f}",
                           "n/a" if unknown else f"{v['projected_300k_cpu_ratio']:.3f} (300K)"])
        result["variants"][variant] = v
        rows.append([f"{variant} (lam {lam:g})", _fmt_rate(bare_rate), _fmt_rate(cell_rate),
                     f"{ratio:.2f} {'PASS' if v['pass'] else 'MISS'}", " ".join(f"{r:.2f}" for r in ratios),
                     f"{cpu_ratio:.2f} {'PASS' if v['cpu_pass'] else 'MISS'}",
                     " ".join(f"{r:.2f}" for r in cpu_ratios),
                     f"{estimate:.2f} {'PASS' if v['component_pass'] else 'MISS'}",
                     f"{v['projected_minutes_bare']:.1f} / {v['projected_minutes_cell']:.1f}",
                     f"{min(shares):.0%}-{max(shares):.0%}"])
    s = result["cell_settings"]
    print(f"car PPO cell vs bare PPO, {n} steps, {opts.cell_repeats} interleaved repeat(s) (bare, cell, ...), "
          f"torch 1 thread; cell {'settings (--cell-set ' + str(settings) + ')' if settings else 'defaults'}: eval {s['eval_episodes']} episodes every {s['eval_every']} steps, "
          f"checkpoint every {s['checkpoint_every']}, ghost V^pi {s['ghost_critic']} (MBB arms), "
          f"replay_every {s['replay_every']}")
    print(_table(["variant", "bare steps/s", "cell steps/s", f"wall cell/bare<={CELL_TARGET_RATIO}", "all",
                  f"CPU cell/bare<={CELL_TARGET_RATIO}", "all", "components", "300K min bare/cell", "cpu share"],
                 rows))
    print("bare = runner.build_model (ghost_critic=False) + model.learn, no callback; cell = runner.train "
          "(progress='none') into a temp dir; steps/s and ratios are medians over the repeats; CPU = this "
          "process's CPU seconds (one thread: equal to wall on an idle core, less sensitive to other load); "
          "components = 1 + the named components' extra CPU seconds / bare's (the breakdown without its 'rest')")
    print(f"\nbreakdown of the median repeat's extra CPU seconds (cell - bare; of_bare = contribution to the CPU "
          f"ratio; 300K = per-call cost x calls of a {CELL_PROJECTED_STEPS // 1000}K cell, or scaled by steps):")
    print(_table(["variant", "component", "seconds", "calls", "ms/call", "of_bare", "300K"], parts_rows))
    for variant, v in result["variants"].items():
        if v["eval_steps_per_evaluate"] is not None:
            print(f"{variant}: {v['eval_steps_per_evaluate']:.0f} env steps per evaluate "
                  f"({s['eval_episodes']} deterministic episodes, at most {s['eval_episodes']} x max_steps)")
    warning = busy_warning(result["variants"])
    result["busy_warning"] = warning
    if warning:
        print(warning)
    return result


# --- driver ---------------------------------------------------------------------------------------

def _machine() -> dict[str, Any]:
    import gymnasium
    import mujoco

    cpu = platform.processor()
    try:
        with open("/proc/cpuinfo") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f if line.startswith("model name")), cpu)
    except OSError:
        pass
    return {"python": platform.python_version(), "numpy": np.__version__, "mujoco": mujoco.__version__,
            "gymnasium": gymnasium.__version__, "platform": platform.platform(), "cpu": cpu,
            "cpu_count": os.cpu_count(), "time": time.strftime("%Y-%m-%dT%H:%M:%S%z")}


def run(names: list[str] | None = None, opts: Options = Options()) -> tuple[dict[str, Any], bool]:
    """Run the named benchmarks (all by default): ``({name: result}, any_crashed)``."""
    results, crashed = {}, False
    for name in names or list(BENCHMARKS):
        print(f"== {name}: {BENCHMARKS[name].help}", flush=True)
        t0 = time.perf_counter()
        try:
            results[name] = BENCHMARKS[name].fn(opts)
        except Exception as exc:   # noqa: BLE001 - a crash of one benchmark doesn't hide the others
            traceback.print_exc()
            results[name] = {"error": f"{type(exc).__name__}: {exc}"}
            crashed = True
        print(f"({name}: {time.perf_counter() - t0:.1f} s)\n", flush=True)
    return results, crashed


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mbb_suite.bench", description=__doc__.splitlines()[0])
    parser.add_argument("--only", action="append", metavar="NAME",
                        help=f"run only this benchmark (repeatable); one of: {', '.join(BENCHMARKS)}")
    parser.add_argument("--json", metavar="PATH", help="write all results (and machine info) as JSON")
    parser.add_argument("--list", action="store_true", help="list the benchmarks and exit")
    parser.add_argument("--seconds", type=float, default=Options.seconds, help="seconds per timed repeat")
    parser.add_argument("--repeats", type=int, default=Options.repeats)
    parser.add_argument("--seed", type=int, default=Options.seed)
    parser.add_argument("--vi-quick", action="store_true", help="vi: only the car default grid")
    parser.add_argument("--vi-no-quadrotor", action="store_true", help="vi: skip the quadrotor 6-D solve")
    parser.add_argument("--ppo-iters", type=int, default=Options.ppo_iters,
                        help="ppo: PPO iterations (n_steps env steps each) per timed repeat")
    parser.add_argument("--cell-steps", type=int, default=Options.cell_steps,
                        help="cell_overhead: env steps of each bare-PPO / cell run")
    parser.add_argument("--cell-repeats", type=int, default=Options.cell_repeats,
                        help="cell_overhead: interleaved (bare, cell) pairs per variant; medians reported")
    parser.add_argument("--cell-set", action="append", default=[], metavar="KEY=VALUE",
                        help="cell_overhead: a RunConfig setting of the timed cells instead of its default "
                             "(repeatable), e.g. --cell-set ghost_critic=false --cell-set replay_every=50")
    args = parser.parse_args(argv)
    if args.list:
        for name, entry in BENCHMARKS.items():
            print(f"{name:12s} {entry.help}")
        return 0
    unknown = [n for n in args.only or [] if n not in BENCHMARKS]
    if unknown:
        parser.error(f"unknown benchmark(s) {', '.join(unknown)}; known: {', '.join(BENCHMARKS)}")
    if args.seconds <= 0 or args.repeats < 1 or args.ppo_iters < 1 or args.cell_steps < 1 or args.cell_repeats < 1:
        parser.error("--seconds must be > 0, --repeats, --ppo-iters, --cell-steps and --cell-repeats >= 1")
    try:
        _cell_settings(args.cell_set)
    except ValueError as exc:
        parser.error(str(exc))
    opts = Options(seconds=args.seconds, repeats=args.repeats, seed=args.seed, vi_quick=args.vi_quick,
                   vi_no_quadrotor=args.vi_no_quadrotor, ppo_iters=args.ppo_iters, cell_steps=args.cell_steps,
                   cell_repeats=args.cell_repeats, cell_set=tuple(args.cell_set))
    results, crashed = run(args.only, opts)
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"machine": _machine(), "options": dataclasses.asdict(opts),
                       "results": results}, f, indent=2, default=float)
            f.write("\n")
        print(f"wrote {args.json}")
    return 1 if crashed else 0


if __name__ == "__main__":
    sys.exit(main())
