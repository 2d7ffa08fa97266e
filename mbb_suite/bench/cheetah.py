"""HalfCheetah-v5 as a reference number: making it (with ``imageio`` stubbed if it is missing) and its
own physics-only loop. Used by the ``env`` and ``car-physics-step`` benchmarks."""

from __future__ import annotations

import sys
import types

import numpy as np

from .common import Loop


class _MissingModule(types.ModuleType):
    """Stand-in for an optional module that is imported but not used on the stepping path."""

    def __getattr__(self, attr):
        if attr.startswith("__"):
            raise AttributeError(attr)
        raise ImportError(f"{self.__name__} is not installed (stubbed by mbb_suite.bench; only {attr!r} was asked for)")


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
