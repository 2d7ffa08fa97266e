"""Policies by name, for ``mbb-suite eval`` and ``mbb-suite replay``.

A policy is a callable ``obs -> action`` in ``[-1, 1]^2``; one with a ``reset()`` method has it
called before every episode. ``make_policy(spec, env, seed)`` accepts

* ``random``    uniform actions from a generator seeded with ``seed``;
* ``vi-greedy`` one-step lookahead on the task's VI solution (``baselines/vi_<task>.npz``; built in
  seconds on first use if missing);
* ``mpc``       the receding-horizon MPC expert of ``mbb_suite.mpc``;
* a path to a trained ``model.zip`` (``mbb-suite train``) or its run directory: its deterministic policy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Callable

import numpy as np

from mbb_suite.envs import MBBEnv
from mbb_suite.paths import data_dir

Policy = Callable[[np.ndarray], np.ndarray]
NAMES = ("random", "vi-greedy", "mpc")


def random_policy(env: MBBEnv, seed: int) -> Policy:
    rng = np.random.default_rng(seed)

    def policy(obs: np.ndarray) -> np.ndarray:
        return rng.uniform(-1.0, 1.0, size=2).astype(np.float32)

    return policy


def vi_greedy_policy(env: MBBEnv, seed: int) -> Policy:
    from mbb_suite import vi

    from mbb_suite.paths import find_input, user_data_dir

    # The task's VI grid: the user's (data folder) or the shipped one; else solved now and cached in the
    # user data folder (never in baselines/). A cached grid of another model hash is solved again.
    name = f"vi_{env.task.name}.npz"
    try:
        return vi.greedy_policy(vi.load(find_input(name), env.task, vi.DEFAULT_GAMMA), env.task)
    except (FileNotFoundError, ValueError):
        result = vi.solve(env.task, progress=False)
        vi.save(result, user_data_dir() / name)
    return vi.greedy_policy(result, env.task)


def mpc_policy(env: MBBEnv, seed: int) -> Policy:
    from mbb_suite.mpc import MPCPolicy

    return MPCPolicy(env.task)


class ModelPolicy:
    """The deterministic policy of a trained SB3 model (PPO or TD3, with or without V^M)."""

    def __init__(self, path: "str | Path"):
        from mbb_suite.rl import MBBPPO, MBBTD3

        path = Path(path)
        if path.is_dir():
            path = path / "model.zip"
        if not path.is_file():
            raise FileNotFoundError(f"no trained model at {path}")
        self.path = path
        errors = []
        for cls in (MBBPPO, MBBTD3):
            try:
                self.model = cls.load(path, device="cpu")
                break
            except Exception as exc:  # noqa: BLE001  (the other algorithm may fit)
                errors.append(f"{cls.__name__}: {exc}")
        else:
            raise ValueError(f"{path}: not a PPO or TD3 model ({'; '.join(errors)})")

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        action, _ = self.model.predict(obs, deterministic=True)
        return action


FACTORIES = {"random": random_policy, "vi-greedy": vi_greedy_policy, "mpc": mpc_policy}


def make_policy(spec: "str | Policy", env: MBBEnv, seed: int = 0) -> Policy:
    """A policy from a name of :data:`FACTORIES`, a model path, or a callable (returned as is)."""
    if callable(spec):
        return spec
    if spec in FACTORIES:
        return FACTORIES[spec](env, seed)
    if Path(spec).exists():
        return ModelPolicy(spec)
    raise ValueError(f"unknown policy {spec!r}: expected one of {sorted(FACTORIES)} or a path to a model.zip")
