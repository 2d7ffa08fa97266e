"""``car-physics-step``: the v1 and v0 cars at other MuJoCo steps, their speed and their drift from the
finest step; HalfCheetah-v5 in the same run as a reference number."""

from __future__ import annotations

from typing import Any

import numpy as np

from .cheetah import _make_half_cheetah
from .common import Options, _fmt_rate, _report_notes, _table, benchmark, measure
from .env import _env_loop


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
