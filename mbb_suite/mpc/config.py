"""The ``[mpc]`` table of a task file, validated into :class:`MPCConfig`.

Every number of appendix problem (15) lives in the task file (docs/design.md, introduction); this module only
reads and checks them. Layout::

    [mpc]
    horizon = 80                  # H
    growth = 1.1                  # gamma, the position-error growth factor (> 1, not a discount)
    position_weight = [10, 10]    # diag(Q)
    action_weight = [1, 1]        # diag(R)
    reference = [3.5, 3.5]        # p_ref
    d_min = 0.277                 # safety distance of the dual obstacle constraints
    obstacle_margin = 0.0         # the MPC boxes are the task's obstacles grown by this (quadrotor: 0.5 = Eq. 19)
    guess_waypoints = []          # optional [[x, y], ...] the cold-start guess passes through
    guess_alternatives = []       # optional list of such lists, tried in turn when a cold solve fails
    max_iter = 1000               # IPOPT iteration limit of a cold solve
    tol = 1e-6                    # IPOPT tolerance

    [mpc.state_bounds]            # S~: [low, high] per state name; states not listed are free
    x = [-4.723, 4.723]

    [mpc.policy]                  # receding-horizon policy (MPCPolicy)
    replan_every = 1              # re-solve every k env steps, replay the plan in between
    max_iter = 100                # IPOPT iteration limit of a warm-started re-solve
    shrinking = true              # horizon K = deadline - t (>= min_horizon) instead of a fixed H
    min_horizon = 10
    arrival_margin = 10           # deadline = first plan step in Gamma_3 + this (-1: deadline = H)
    max_failures = 3              # failed warm steps in a row (plan replayed) before a cold full-H solve
    free_steps = 2                # no S~ / obstacle constraints on the steps s_0 fixes (see MPCPolicy)
    horizon = 140                 # H of the policy's solves (default: mpc.horizon)
    d_min = 0.3                   # safety distance of the policy's solves (default: mpc.d_min)
    model = "appendix"            # plan with the reduced model ([model]) or "matched": the full system's
                                  # parameters, action range, goal and obstacles ([robot], [action], ...)
    integrator = "euler"          # discretisation of the policy's solves: "euler" (problem (15)) or "rk4"
                                  # (one RK4 step per T_s, input held: the MuJoCo body's zero-order hold)
    [mpc.policy.state_bounds]     # optional: S~ of the policy's solves (e.g. the full system's collision margins)

The dataset generator (``mbb-suite mpc``) always solves the reduced model: the terminal set Gamma_3 is
the model's goal (``[model.goal]``, default ``[goal]``), the input set Delta the model's action range
(``[model.action]``), the obstacles the model's (``[[model.obstacles]]``) grown by ``obstacle_margin``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbb_suite import task as task_lib
from mbb_suite.task import _Reader

__all__ = ["MPCConfig", "PolicyConfig"]


@dataclass(frozen=True)
class PolicyConfig:
    replan_every: int = 1
    max_iter: int = 100
    shrinking: bool = True
    min_horizon: int = 10
    free_steps: int = 0
    arrival_margin: int | None = None
    max_failures: int = 3
    model: str = "appendix"                  # "appendix" (the reduced model) or "matched" (the full system's)
    horizon: int | None = None               # H of the policy's first solve (None: mpc.horizon)
    d_min: float | None = None               # safety distance of the policy's solves (None: mpc.d_min)
    state_low: np.ndarray | None = None      # S~ of the policy's solves (None: the problem's)
    state_high: np.ndarray | None = None
    integrator: str = "euler"                # "euler" (problem (15)) or "rk4" (policy solves only)


@dataclass(frozen=True)
class MPCConfig:
    horizon: int
    growth: float
    position_weight: np.ndarray
    action_weight: np.ndarray
    reference: np.ndarray
    d_min: float
    obstacle_margin: float
    state_low: np.ndarray        # S~ (with -inf / +inf for free states)
    state_high: np.ndarray
    guess_waypoints: np.ndarray  # (k, 2), possibly empty
    guess_alternatives: tuple    # of (k, 2) arrays: waypoints tried in turn when a cold solve fails
    max_iter: int
    tol: float
    policy: PolicyConfig

    @classmethod
    def from_task(cls, task: "str | task_lib.Task") -> "MPCConfig":
        task = task_lib.load(task)
        r = task_lib.solver_table(task, "mpc", "MPC settings")
        horizon = r.integer("horizon", positive=True)
        growth = r.number("growth", positive=True)
        q = r.vector("position_weight", 2)
        rr = r.vector("action_weight", 2)
        for key, vec in (("position_weight", q), ("action_weight", rr)):
            if np.any(vec < 0):
                raise r.error(key, f"weights must be >= 0, got {vec.tolist()}")
        reference = r.vector("reference", 2)
        d_min = r.number("d_min", nonnegative=True)
        margin = r.number("obstacle_margin", 0.0, nonnegative=True)
        waypoints = _waypoints(r, "guess_waypoints", r._raw("guess_waypoints", []))
        alternatives_raw = r._raw("guess_alternatives", [])
        if not isinstance(alternatives_raw, list):
            raise r.error("guess_alternatives", f"expected a list of waypoint lists, got {alternatives_raw!r}")
        alternatives = tuple(_waypoints(r, "guess_alternatives", w) for w in alternatives_raw)
        max_iter = r.integer("max_iter", 1000, positive=True)
        tol = r.number("tol", 1e-6, positive=True)

        low, high = _state_bounds(r, task)

        policy = PolicyConfig()
        pol = r.sub("policy", required=False)
        if pol is not None:
            replan = pol.integer("replan_every", 1, positive=True)
            warm_iter = pol.integer("max_iter", 100, positive=True)
            shrinking = pol._raw("shrinking", True)
            if not isinstance(shrinking, bool):
                raise pol.error("shrinking", f"expected true or false, got {shrinking!r}")
            min_horizon = pol.integer("min_horizon", 10, positive=True)
            if min_horizon > horizon:
                raise pol.error("min_horizon", f"must be <= mpc.horizon = {horizon}, got {min_horizon}")
            free_steps = pol.integer("free_steps", 0)
            if not 0 <= free_steps < min_horizon:
                raise pol.error("free_steps", f"must be in 0..min_horizon-1 = {min_horizon - 1}, got {free_steps}")
            arrival = pol.integer("arrival_margin", -1)
            max_failures = pol.integer("max_failures", 3, positive=True)
            model = pol.string("model", "appendix")
            if model not in ("appendix", "matched"):
                raise pol.error("model", f"expected 'appendix' or 'matched', got {model!r}")
            integrator = pol.string("integrator", "euler")
            if integrator not in ("euler", "rk4"):
                raise pol.error("integrator", f"expected 'euler' or 'rk4', got {integrator!r}")
            p_low = p_high = None
            if "state_bounds" in pol.table:
                p_low, p_high = _state_bounds(pol, task)
            p_horizon = pol.integer("horizon", horizon, positive=True)
            p_dmin = pol.number("d_min", d_min, nonnegative=True)
            if p_horizon < min_horizon:
                raise pol.error("horizon", f"must be >= mpc.policy.min_horizon = {min_horizon}, got {p_horizon}")
            policy = PolicyConfig(replan, warm_iter, shrinking, min_horizon, free_steps,
                                  None if arrival < 0 else arrival, max_failures, model, horizon=p_horizon, d_min=p_dmin,
                                  state_low=p_low, state_high=p_high, integrator=integrator)
            pol.done()
        r.done()

        for arr in (low, high, waypoints):
            arr.flags.writeable = False
        return cls(horizon=horizon, growth=growth, position_weight=q, action_weight=rr, reference=reference,
                   d_min=d_min, obstacle_margin=margin, state_low=low, state_high=high,
                   guess_waypoints=waypoints, guess_alternatives=alternatives, max_iter=max_iter, tol=tol, policy=policy)


    def for_policy(self) -> "MPCConfig":
        """The problem the receding-horizon policy solves: S~ replaced by ``[mpc.policy.state_bounds]``."""
        from dataclasses import replace

        config = replace(self, horizon=self.policy.horizon or self.horizon,
                         d_min=self.d_min if self.policy.d_min is None else self.policy.d_min)
        if self.policy.state_low is None:
            return config
        return replace(config, state_low=self.policy.state_low, state_high=self.policy.state_high)


def _state_bounds(reader: _Reader, task: task_lib.Task) -> tuple[np.ndarray, np.ndarray]:
    """``[... .state_bounds]``: [low, high] per state name; states not listed are free."""
    names = task.robot.state_names
    low = np.full(len(names), -np.inf)
    high = np.full(len(names), np.inf)
    bounds = reader.sub("state_bounds", required=False)
    if bounds is not None:
        for key in list(bounds.table):
            if key not in names:
                raise bounds.error(key, f"unknown state name (value {bounds.table[key]!r}); "
                                        f"the {task.robot.name} state is {list(names)}")
            lo, hi = bounds.vector(key, 2)
            if lo >= hi:
                raise bounds.error(key, f"expected [low, high] with low < high, got {[lo, hi]}")
            i = names.index(key)
            low[i], high[i] = lo, hi
        bounds.done()
    for arr in (low, high):
        arr.flags.writeable = False
    return low, high


def _waypoints(reader: _Reader, key: str, value) -> np.ndarray:
    if not isinstance(value, list) or not all(
        isinstance(w, list) and len(w) == 2 and all(isinstance(v, (int, float)) and not isinstance(v, bool)
                                                    and np.isfinite(v) for v in w) for w in value):
        raise reader.error(key, f"expected a list of [x, y] pairs of finite numbers, got {value!r}")
    out = np.array(value, dtype=float).reshape(-1, 2)
    out.flags.writeable = False
    return out
