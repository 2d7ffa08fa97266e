"""Full observations at given low-dimensional states: the robot placed in the MuJoCo scene and its
rays cast there (VI samples and MPC labels become V^M training data this way)."""

from __future__ import annotations

import numpy as np
from tqdm import tqdm

from mbb_suite.io.console import interactive


def render_observations(task, states: np.ndarray, progress: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Full observations for low-dim states: the robot is teleported to each state in the MuJoCo
    scene (no stepping) and the rays are cast there. Returns ``(obs, kept)``: states the scene finds
    in contact (possible at the margin of the geometric test) are dropped and reported in ``kept``."""
    from mbb_suite import envs   # the package face (make)

    env = envs.make(task)
    obs, kept = [], []
    for i, s in enumerate(tqdm(states, desc="render rays", disable=not progress or not interactive(), leave=False)):
        try:
            o, _ = env.reset(options={"state": s})
        except ValueError:
            continue
        obs.append(o)
        kept.append(i)
    return np.array(obs, dtype=np.float32).reshape(-1, env.task.obs_dim), np.array(kept, dtype=int)
