"""The labels of the MPC value dataset (docs/methods.md, "MPC expert"): the D5 event of a state
(:func:`state_events`) and the discounted sparse return along one planned trajectory, truncated after
its first terminal state (:func:`label_trajectory`)."""

from __future__ import annotations

import numpy as np

from mbb_suite import task as task_lib

GOAL_TOLERANCE = 1e-6   # slack of the goal test in labels: IPOPT leaves s_H on the boundary of Gamma_3 up to tol


def state_events(task: "str | task_lib.Task", states: np.ndarray, goal_tol: float = GOAL_TOLERANCE) -> np.ndarray:
    """D5 event of each state ``(..., state_dim)`` as a string array: the first of ``collision``
    (geometric: the position lies in an obstacle grown by the robot radius or outside the arena shrunk
    by it, ``Task.in_obstacle`` / ``Task.outside_arena``), ``tilt`` (``|angle| > limits.tilt_angle``),
    ``goal`` (the task's goal set, up to ``goal_tol``), ``trap`` (the trap set), else ``none``; the sets
    are the reduced model's (``[model]``: Gamma_3 and its obstacles), the radius the full robot's."""
    task = task_lib.load(task).reduced()
    s = np.asarray(states, dtype=float)
    p, angle = task.position(s), task.angle(s)
    radius = task.params["radius"]
    events = np.full(s.shape[:-1], "none", dtype=object)

    def region_contains(region, tol):
        if region.is_disc:
            inside = np.linalg.norm(p - region.center, axis=-1) <= region.radius + tol
        else:
            inside = np.all((p >= region.low - tol) & (p <= region.high + tol), axis=-1)
        if region.angle_center is not None:
            inside &= np.abs(task_lib.wrap_angle(angle - region.angle_center)) <= region.angle_tolerance + tol
        return inside

    # Assign in reverse priority so that the first event of D5 wins.
    if task.trap is not None:
        events[region_contains(task.trap, 0.0)] = "trap"
    events[region_contains(task.goal, goal_tol)] = "goal"
    if task.tilt_angle is not None:
        events[np.abs(angle) > task.tilt_angle] = "tilt"
    events[task.in_obstacle(p, margin=radius) | task.outside_arena(p, margin=radius)] = "collision"
    return events.astype(str)


def label_trajectory(task: "str | task_lib.Task", states: np.ndarray, gamma: float,
                     goal_tol: float = GOAL_TOLERANCE) -> tuple[np.ndarray, np.ndarray]:
    """Discounted sparse return of each state of one trajectory ``(T, state_dim)`` (docs/methods.md).

    ``r_j`` is the task's reward of the D5 event of ``s_j`` (:func:`state_events`; 0 for ``none``);
    going backwards, ``V_j = r_j`` if ``j`` is the last row or ``s_j`` is terminal, else
    ``r_j + gamma V_{j+1}``; the trajectory is truncated after its first terminal state (no
    bootstrap at the horizon end). Returns ``(labels, events)`` of the kept rows ``0..t*``.
    """
    task = task_lib.load(task).reduced()
    events = state_events(task, states, goal_tol)
    terminal = np.flatnonzero(events != "none")
    end = int(terminal[0]) + 1 if len(terminal) else len(events)
    events = events[:end]
    rewards = np.array([0.0 if e == "none" else task.rewards[e] for e in events])
    labels = np.empty(end)
    for j in range(end - 1, -1, -1):
        if j == end - 1 or events[j] != "none":
            labels[j] = rewards[j]
        else:
            labels[j] = rewards[j] + gamma * labels[j + 1]
    return labels, events
