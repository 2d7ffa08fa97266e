"""The env floor (issue 24 item 8), part of ``env``: where a v1 env step's time goes, and the batched
rollout's per-learner env cost against a single ``gym.make`` env, in the same run.

Loops per v1 task (interleaved with the others of ``env`` by :func:`measure`):

* ``{task}/batched x N``: :class:`mbb_suite.envs.vector.VectorEnv` over ``N`` Monitor-wrapped envs
  (``cell.make_env``'s wrapper), random actions, an env reset when its episode ends -- what the
  batched PPO rollout does per step; its rate is counted in learner steps (N per vector step);
* ``{task}/mj_step only``: ``frame_skip`` x ``mj_step`` on the env's model, the physics without rays;
* ``{task}/rays only``: the env's own ray cast (fan + one ``mj_multiRay``) at a fixed pose.

``batched_env_ratio`` = per-learner batched step time / ``gym.make`` step time (medians of the
interleaved repeats); the breakdown splits the ``gym.make`` step into physics, rays and the rest
(Python: actions, events, observation, wrappers).
"""

from __future__ import annotations

import numpy as np

from .common import Loop

BATCH = 10                 # learners in the batch (fig4's batches hold 5, the engine bench 10)
TARGET_BATCHED_RATIO = 0.8


def batched_loop(name: str, task: str, seed: int, n: int = BATCH) -> tuple[Loop, list]:
    """``n`` Monitor-wrapped envs stepped by one ``VectorEnv``; ``run`` counts learner steps."""
    from stable_baselines3.common.monitor import Monitor

    from mbb_suite import envs
    from mbb_suite.envs.vector import VectorEnv

    members = [Monitor(envs.make(task), info_keywords=("event",)) for _ in range(n)]
    for k, env in enumerate(members):
        env.reset(seed=seed + k)
    vec = VectorEnv(members)
    rng = np.random.default_rng(seed)

    def run(actions: np.ndarray) -> int:
        resets = 0
        for a in actions[::n]:          # one vector step per n learner steps
            _, _, terminated, truncated, _ = vec.step(a)
            for k in np.flatnonzero(terminated | truncated).tolist():
                vec.reset(k)
                resets += 1
        return resets

    def inputs(steps: int) -> np.ndarray:   # one (n, 2) row per learner step; run takes every n-th
        return rng.uniform(-1, 1, (max(n, steps - steps % n), n, 2)).astype(np.float32)

    return Loop(name, run, inputs), members


def mj_step_loop(name: str, env, seed: int) -> Loop:
    """``frame_skip`` x ``mj_step`` per step at random in-range controls, the start state restored
    every 100 steps and at a hazard contact (as the ``physics`` loop, without its ray cast)."""
    import mujoco

    env.reset(seed=seed)
    m, d = env.model, env.data
    qpos0, qvel0, fs = d.qpos.copy(), d.qvel.copy(), env._frame_skip
    lo, hi = m.actuator_ctrlrange[:, 0].copy(), m.actuator_ctrlrange[:, 1].copy()
    sensordata, adr, rng, count = d.sensordata, env._hazard_adr, np.random.default_rng(seed), [0]

    def run(ctrls: np.ndarray) -> int:
        resets, k, step, ctrl = 0, count[0], mujoco.mj_step, d.ctrl
        for c in ctrls:
            ctrl[:] = c
            for _ in range(fs):
                step(m, d)
            k += 1
            if k >= 100 or sensordata[adr] > 0:
                mujoco.mj_resetData(m, d)
                d.qpos[:], d.qvel[:] = qpos0, qvel0
                resets, k = resets + 1, 0
        count[0] = k
        return resets

    return Loop(name, run, lambda n: rng.uniform(lo, hi, (n, len(lo))))


def rays_loop(name: str, env, seed: int) -> Loop:
    """The env's ray cast (``_cast_rays``: fan rotation + one ``mj_multiRay``) at its start pose."""
    env.reset(seed=seed)
    cast, rng = env._cast_rays, np.random.default_rng(seed)

    def run(angles: np.ndarray) -> int:
        for a in angles.tolist():
            cast(a)
        return 0

    return Loop(name, run, lambda n: rng.uniform(-np.pi, np.pi, n))


def floor_report(tasks: list[str], rates: dict) -> dict:
    """Per task: the breakdown of a ``gym.make`` step (us, medians) and ``batched_env_ratio``."""
    med = {k: v["median"] for k, v in rates.items()}
    out = {}
    for task in tasks:
        us = lambda loop: 1e6 / med[f"{task}/{loop}"]  # noqa: E731
        single, batched = us("gym.make"), us(f"batched x {BATCH}")
        physics, rays = us("mj_step only"), us("rays only")
        out[task] = {"gym_make_us": single, "batched_per_learner_us": batched, "mj_step_us": physics,
                     "rays_us": rays, "rest_us": single - physics - rays,
                     "batched_env_ratio": batched / single, "batch": BATCH}
    return out


def print_floor(report: dict) -> None:
    print(f"the env floor (issue 24 item 8), medians, us per step: gym.make = mj_step x frame_skip + rays + rest; "
          f"batched = per learner, {BATCH} Monitor-wrapped envs in one VectorEnv")
    for task, r in report.items():
        verdict = "PASS" if r["batched_env_ratio"] <= TARGET_BATCHED_RATIO else "MISS"
        print(f"  {task:10s} gym.make {r['gym_make_us']:6.1f} = mj_step {r['mj_step_us']:5.1f} + rays {r['rays_us']:5.1f} "
              f"+ rest {r['rest_us']:5.1f}; batched {r['batched_per_learner_us']:6.1f}  "
              f"batched_env_ratio {r['batched_env_ratio']:.2f} (target <= {TARGET_BATCHED_RATIO}: {verdict})")
