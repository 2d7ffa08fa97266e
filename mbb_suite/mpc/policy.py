"""Receding-horizon MPC policy for the gym envs of the suite."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mbb_suite import task as task_lib
from mbb_suite.mpc.config import MPCConfig
from mbb_suite.mpc.solver import MPCResult, MPCSolver

__all__ = ["MPCPolicy", "PolicyStep", "get_solver"]

_SOLVERS: dict[tuple, MPCSolver] = {}


def get_solver(task: "str | task_lib.Task", horizon: int | None = None, max_iter: int | None = None,
               warm_max_iter: int | None = None, model: str = "appendix", policy: bool = False) -> MPCSolver:
    """A cached :class:`MPCSolver` (building one takes ~0.5-1 s; it is reused across policies).
    ``model``: plan with the reduced model or the ``matched`` full system; ``policy``: the problem of
    the receding-horizon policy (``[mpc.policy.state_bounds]`` in place of S~, ``[mpc.policy]
    integrator`` in place of Euler)."""
    task = task_lib.load(task)
    key = (task.hash, task.source, horizon, max_iter, warm_max_iter, model, policy)
    if key not in _SOLVERS:
        config = MPCConfig.from_task(task)
        _SOLVERS[key] = MPCSolver(task, config=config.for_policy() if policy else config, horizon=horizon,
                                  max_iter=max_iter, warm_max_iter=warm_max_iter, model=model,
                                  integrator=config.policy.integrator if policy else "euler")
    return _SOLVERS[key]


@dataclass
class PolicyStep:
    """What the policy did at one env step (``history`` of :class:`MPCPolicy`)."""

    step: int
    solved: bool              # an NLP was solved at this step (else the plan was replayed)
    status: str               # IPOPT status of that solve ("" when replaying)
    success: bool
    iterations: int           # IPOPT iterations of all solves of this step
    solve_time: float         # seconds in IPOPT of all solves of this step
    fallback: str             # "" | "extend" (deadline moved) | "cold" (cold full-H re-solve) | "replay" (all failed)
    nlp_solves: int = 0       # NLP solves at this step (retries included; iterations / solve_time sum them)


class MPCPolicy:
    """``policy(obs) -> action in [-1, 1]^2`` by receding-horizon MPC on problem (15).

    At every ``replan_every``-th call it reads the low-dim state from ``obs[:state_dim]`` (or the
    ``state`` argument: pass ``info["state"]`` for float64 precision), solves problem (15) warm-started
    from the previous solution shifted by the number of steps since that solve, and applies the first
    planned input; in between it replays the plan's next inputs open loop (``replan_every = 1``, the
    default of the shipped task files, re-solves at every step).

    Horizon (``shrinking``, default true): the first solve uses the task's H and sets a deadline D
    (env steps): the step at which that plan first enters Gamma_3 plus ``arrival_margin`` (capped at
    H; a negative margin means D = H). Later solves use ``K = max(D - t, min_horizon)``, so Gamma_3
    stays at the same absolute time and the shifted previous plan is (nearly) optimal for the new
    problem; the short K also makes re-solves cheap (the quadrotor plan arrives after ~45 of its 140
    steps, and hovering the rest of the way only costs IPOPT iterations). With a
    fixed H (``shrinking = false``) the car never turns into the heading window: the terminal
    constraint is always H steps away and the cost has no heading term.

    ``free_steps = j`` (task file: car 1, quadrotor 2) drops S~ and the obstacle constraints at the
    first j steps of every policy solve: those positions are fixed by the measured state (p_0; for
    the quadrotor's Euler model p_1 = p_0 + T_s v_0 too, with ``integrator = "rk4"`` nearly so), so
    the constraints there decide nothing but make the whole problem infeasible whenever the full
    system ends a step a little inside the d_min margin the plan was hugging. (``MPCSolver.solve`` keeps them by default, as in (15).)

    Failures: a failed warm solve is retried warm with the horizon doubled (the deadline moves: the
    full system lags the model); if that fails too, the policy replays the last successful plan and
    tries again at the next step. After ``max_failures`` failed steps in a row, or when fewer than
    ``min_horizon`` planned steps are left, it re-solves cold from the heuristic guess with the full
    H (which resets the deadline). Past the end of the last plan it holds its last input. Every solve is recorded in ``history`` with its IPOPT status.

    ``predicted_states`` / ``predicted_actions`` hold the plan in use (for a Rerun replay);
    ``last_result`` the latest :class:`MPCResult`.
    """

    def __init__(self, task: "str | task_lib.Task", replan_every: int | None = None,
                 horizon: int | None = None, warm_max_iter: int | None = None, shrinking: bool | None = None,
                 min_horizon: int | None = None, free_steps: int | None = None, arrival_margin: int | None = None,
                 max_failures: int | None = None,
                 solver: MPCSolver | None = None):
        self.task = task_lib.load(task)
        config = MPCConfig.from_task(self.task).policy
        self.replan_every = int(replan_every if replan_every is not None else config.replan_every)
        if self.replan_every < 1:
            raise ValueError(f"replan_every must be >= 1, got {self.replan_every}")
        self.model = config.model
        self.solver = solver if solver is not None else get_solver(self.task, horizon=horizon,
                                                                   warm_max_iter=warm_max_iter,
                                                                   model=config.model, policy=True)
        self.shrinking = config.shrinking if shrinking is None else bool(shrinking)
        self.min_horizon = min(int(min_horizon if min_horizon is not None else config.min_horizon),
                               self.solver.horizon)
        self.free_steps = int(config.free_steps if free_steps is None else free_steps)
        self.max_failures = int(config.max_failures if max_failures is None else max_failures)
        self.arrival_margin = config.arrival_margin if arrival_margin is None else arrival_margin
        if self.arrival_margin is not None and self.arrival_margin < 0:
            self.arrival_margin = None
        self._mid = 0.5 * (self.task.action_high + self.task.action_low)
        self._half = 0.5 * (self.task.action_high - self.task.action_low)
        self._angle = self.task.robot.angle_index
        self._free_angle = not np.isfinite(self.solver.config.state_low[self._angle])
        self.reset()

    def reset(self) -> None:
        """Forget the plan (call at every episode start)."""
        self.last_result: MPCResult | None = None
        self._plan: MPCResult | None = None   # last successful solve
        self._since = 0                       # env steps since the plan's first state
        self._calls = 0
        self._deadline = self.solver.horizon
        self._failures = 0                    # consecutive failed solves
        self.history: list[PolicyStep] = []

    @property
    def predicted_states(self) -> np.ndarray | None:
        """``(K+1, n)`` planned states of the plan in use (from the step it was computed)."""
        return None if self._plan is None else self._plan.states

    @property
    def predicted_actions(self) -> np.ndarray | None:
        return None if self._plan is None else self._plan.actions

    def physical_action(self, obs=None, state=None) -> np.ndarray:
        """The physical input (task action units) for this step; advances the policy by one step."""
        if state is None:
            if obs is None:
                raise ValueError("pass obs or state")
            state = np.asarray(obs, dtype=float)[: self.task.state_dim]
        s = np.array(state, dtype=float).reshape(self.task.state_dim)
        step = self._calls
        self._calls += 1
        due = self._plan is None or step % self.replan_every == 0 or self._since >= self._plan.horizon
        if not due:
            self._since += 1
            self.history.append(PolicyStep(step, False, "", True, 0, 0.0, "", 0))
            return self._plan_action(self._since - 1)
        if self._plan is not None and self._free_angle:
            # Same heading branch as the plan (theta is free in the MPC, wrapped in the obs).
            ref = self._plan.states[min(self._since, self._plan.horizon), self._angle]
            s[self._angle] += 2 * np.pi * np.round((ref - s[self._angle]) / (2 * np.pi))
        H = self.solver.horizon
        fs = self.free_steps
        fallback = ""
        spent = [0.0, 0, 0]   # seconds, IPOPT iterations, NLP solves of this step

        def solve(**kw) -> MPCResult:
            r = self.solver.solve(s, free_steps=fs, **kw)
            spent[0] += r.solve_time
            spent[1] += r.iterations
            spent[2] += 1
            return r

        def cold() -> MPCResult:
            r = solve(horizon=H)
            deadline = self._arrival(r)
            if r.success and self.shrinking and deadline < H:
                # Re-solve at once on the deadline's horizon, so the next warm start matches its problem.
                r2 = solve(warm=r, shift=0, horizon=deadline)
                r = r2 if r2.success else r
                deadline = r.horizon
            self._deadline = step + deadline
            return r

        if self._plan is not None:
            K = max(self._deadline - step, self.min_horizon) if self.shrinking else H
            result = solve(warm=self._plan, shift=self._since, horizon=K)
            if not result.success and K < H:
                # The deadline is out of reach (the full system lags the model): move it, warm.
                K2 = min(H, 2 * K)
                retry = solve(warm=self._plan, shift=self._since, horizon=K2)
                fallback = "extend"
                if retry.success:
                    result = retry
                    self._deadline = step + K2
            if not result.success and (self._plan.horizon - self._since < self.min_horizon
                                       or self._failures + 1 >= self.max_failures):
                # The plan is (nearly) used up or keeps failing: start over, cold, with the full H.
                fallback = "cold"
                retry = cold()
                result = retry if retry.success else result
        else:
            result = cold()
        self.last_result = result
        self._failures = 0 if result.success else self._failures + 1
        if result.success:
            self._plan, self._since = result, 1
            self.history.append(PolicyStep(step, True, result.status, True, spent[1], spent[0], fallback, spent[2]))
            return result.actions[0].copy()
        self.history.append(PolicyStep(step, True, result.status, False, spent[1], spent[0],
                                       "replay" if self._plan is not None else "none", spent[2]))
        if self._plan is None:
            # Nothing to replay yet: the failed solve's first input is all there is.
            return np.clip(result.actions[0], self.task.action_low, self.task.action_high)
        self._since += 1
        return self._plan_action(self._since - 1)

    def _arrival(self, result: MPCResult) -> int:
        """Deadline (steps from the solve) after a full-H cold solve: the plan's first step in Gamma_3
        plus ``arrival_margin`` (capped at H), or H when the margin is off or the solve failed."""
        H = result.horizon
        if self.arrival_margin is None or not result.success:
            return H
        inside = [k for k in range(H + 1) if self.solver.in_terminal_set(result.states[k])]
        return H if not inside else int(min(H, max(inside[0] + self.arrival_margin, self.min_horizon)))

    def _plan_action(self, k: int) -> np.ndarray:
        return self._plan.actions[min(k, self._plan.horizon - 1)].copy()

    def to_normalized(self, physical: np.ndarray) -> np.ndarray:
        """Physical input -> the env's [-1, 1] action (inverse of the env's linear map)."""
        return np.clip((np.asarray(physical, dtype=float) - self._mid) / self._half, -1.0, 1.0).astype(np.float32)

    def __call__(self, obs, state=None) -> np.ndarray:
        return self.to_normalized(self.physical_action(obs, state))

    def stats(self) -> dict:
        """Summary of ``history``: solves, failures, iterations and solve times."""
        solves = [h for h in self.history if h.solved]
        times = np.array([h.solve_time for h in solves]) if solves else np.zeros(0)
        return {
            "steps": len(self.history), "solves": len(solves),
            "failures": sum(not h.success for h in solves),
            "fallbacks": sum(bool(h.fallback) for h in solves),
            "statuses": sorted({h.status for h in solves}),
            "median_solve_time": float(np.median(times)) if len(times) else float("nan"),
            "max_solve_time": float(np.max(times)) if len(times) else float("nan"),
            "mean_iterations": float(np.mean([h.iterations for h in solves])) if solves else float("nan"),
        }
