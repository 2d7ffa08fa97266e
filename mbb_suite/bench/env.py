"""``env``: env steps/s of the six tasks (unwrapped and through ``gym.make``) against the physics-only
cost of the same model; HalfCheetah-v5 as a reference number."""

from __future__ import annotations

from typing import Any

import numpy as np

from .cheetah import _cheetah_physics_loop, _make_half_cheetah
from . import env_floor
from .common import Loop, Options, _fmt_rate, _report_notes, _table, _verdict, benchmark, measure


# Target (design decision D10): every task's env steps/s >= 0.7 x the physics-only steps/s of the same
# model (frame_skip x mj_step + one mj_multiRay): the env's Python costs at most 3/7 of its physics. The
# earlier "car env >= 2 x HalfCheetah-v5" target is retired (D10): HalfCheetah-v5 is a reference number.
ENV_TARGET_PHYSICS_RATIO = 0.7
FLOOR_TASKS = ["car", "quadrotor", "trap_goal"]   # the v1 tasks: env_floor's loops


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


@benchmark("env", "env steps/s of every task (unwrapped, gym.make) vs the physics-only cost of its model")
def _bench_env(opts: Options) -> dict:
    import gymnasium as gym
    import mujoco

    from mbb_suite import envs

    tasks = list(envs.ENV_IDS)
    loops, keep, keep_floor = [], [], []
    for i, task in enumerate(tasks):
        seed = opts.seed + i
        raw = envs.make(task)
        wrapped = gym.make(envs.ENV_IDS[task])
        ref = envs.make(task)                       # separate model/data for the physics-only loop
        keep += [raw, wrapped, ref]
        loops += [_env_loop(f"{task}/unwrapped", raw, seed), _env_loop(f"{task}/gym.make", wrapped, seed),
                  _physics_loop(f"{task}/physics", ref, seed)]
        if task in FLOOR_TASKS:   # the env floor: the batched rollout's env and a step's breakdown
            loop, members = env_floor.batched_loop(f"{task}/batched x {env_floor.BATCH}", task, seed)
            parts = envs.make(task)
            keep_floor += [*members, parts]
            loops += [loop, env_floor.mj_step_loop(f"{task}/mj_step only", parts, seed),
                      env_floor.rays_loop(f"{task}/rays only", parts, seed)]
    cheetah, cheetah_note = _make_half_cheetah()
    if cheetah is not None:
        loops += [_env_loop("HalfCheetah-v5/gym.make", cheetah, opts.seed),
                  _cheetah_physics_loop("HalfCheetah-v5/physics", cheetah, opts.seed)]

    rates = measure(loops, opts)
    for name in [k for k in rates if " x " in k]:   # the batched loop ran learner steps in vector steps
        rates[name]["learner_steps_per_s_note"] = f"rates count learner steps ({env_floor.BATCH} per vector step)"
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
    result["env_floor"] = env_floor.floor_report(FLOOR_TASKS, rates)
    result["batched_env_ratio"] = max(r["batched_env_ratio"] for r in result["env_floor"].values())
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
    env_floor.print_floor(result["env_floor"])
    _report_notes(result, rates, cheetah_note)
    for env in keep + keep_floor + ([cheetah] if cheetah is not None else []):
        env.close()
    return result
