"""Appendix problem (15) as one CasADi NLP solved by IPOPT.

Decision vector ``w = [s_0..s_H, a_0..a_{H-1}, lambda_0^(1..M)..lambda_H^(1..M)]`` (step-major); the
NLP parameters are the initial state and the per-step cost weights. Constraints, in this order (the
order matters for shifting the multipliers of a warm start):

1. ``s_0 = s_initial``;
2. Euler dynamics ``s_{k+1} = s_k + T_s f(s_k, a_k)``, k = 0..H-1, with ``T_s = task.dt`` (the
   receding-horizon policy may ask for ``integrator = "rk4"``, one RK4 step per T_s with the input
   held: ``[mpc.policy] integrator``; problem (15) and the dataset generator keep Euler);
3. for every step k = 0..H and obstacle m: ``(A p_k - b)^T lambda_k^(m) >= d_min`` and
   ``||A^T lambda_k^(m)||_2^2 <= 1`` (the squared norm: the same set, smooth at 0);
4. Gamma_3 at the last step: the goal disc ``||p - c||^2 <= r^2`` and, for the car's free heading,
   ``cos(theta - theta_g) >= cos(tol)`` (= ``|wrap(theta - theta_g)| <= tol``); written for every
   step and switched on through ``lbg``/``ubg`` at the active horizon only.

Simple bounds carry Delta (``a_k``), S~ (``s_k``), ``lambda >= 0`` and the box parts of Gamma_3
(the quadrotor's goal box and pitch window). Cost: ``sum_k gamma^(k+1) e_k^T Q e_k + a_k^T R a_k +
gamma^(H+1) e_H^T Q e_H`` times the constant ``1 / (gamma^(H+1) max Q)`` (same minimiser; keeps IPOPT's
objective O(1)).

The NLP is built once per (task, H). ``solve(..., horizon=K)`` with K < H solves exactly the K-step
problem (15) in the same NLP: the steps past K get zero cost weights, no constraints, fixed inputs
and zero duals (IPOPT removes fixed variables). Two IPOPT instances share the NLP: a cold one and a
warm one (``warm_start_init_point``, adaptive barrier update) fed with the shifted primal-dual
solution of the previous solve.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from mbb_suite import models
from mbb_suite import task as task_lib
from mbb_suite.mpc.config import MPCConfig

__all__ = ["MPCSolver", "MPCResult", "obstacle_boxes", "box_distance"]

# A of Eq. (17): the four faces of an axis-aligned box, A p <= b with b = [-lo_x, hi_x, -lo_y, hi_y].
_A = np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, -1.0], [0.0, 1.0]])


def obstacle_boxes(task: task_lib.Task, config: MPCConfig) -> np.ndarray:
    """The MPC obstacle boxes ``(M, 2, 2)`` ([m, 0] = low, [m, 1] = high): the task's grown by the margin."""
    m = config.obstacle_margin
    return np.array([[box.low - m, box.high + m] for box in task.obstacles]).reshape(-1, 2, 2)


def box_distance(points: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """Euclidean distance ``(..., M)`` from points ``(..., 2)`` to boxes ``(M, 2, 2)`` (0 inside)."""
    p = np.asarray(points, dtype=float)[..., None, :]
    gap = np.maximum(np.maximum(boxes[:, 0] - p, p - boxes[:, 1]), 0.0)
    return np.linalg.norm(gap, axis=-1)


@dataclass
class MPCResult:
    """One solve of problem (15). ``success`` is IPOPT's own verdict (``Solve_Succeeded`` or
    ``Solved_To_Acceptable_Level``); ``status`` is its return status string, kept for every failure."""

    status: str
    success: bool
    states: np.ndarray        # (H+1, n)
    actions: np.ndarray       # (H, 2), physical units
    lambdas: np.ndarray       # (H+1, M, 4)
    cost: float
    solve_time: float         # wall-clock seconds of the IPOPT call(s)
    iterations: int           # IPOPT iterations (summed over the attempts)
    initial_state: np.ndarray
    warm: bool                # whether the solve started from a previous solution
    max_violation: float      # largest constraint / bound violation of the returned point
    attempts: list = field(default_factory=list)   # IPOPT status of every start tried (alternative guesses)
    _w: np.ndarray = field(repr=False, default=None)
    _lam_x: np.ndarray = field(repr=False, default=None)
    _lam_g: np.ndarray = field(repr=False, default=None)

    @property
    def horizon(self) -> int:
        return len(self.actions)


class MPCSolver:
    """Problem (15) for one task, built once. ``solve(s0)`` cold-starts from the heuristic guess;
    ``solve(s0, warm=previous_result)`` warm-starts from the previous solution shifted by ``shift`` steps
    (primal and dual), with IPOPT's ``warm_start_init_point``."""

    def __init__(self, task: "str | task_lib.Task", config: MPCConfig | None = None, horizon: int | None = None,
                 max_iter: int | None = None, warm_max_iter: int | None = None,
                 ipopt_options: dict | None = None, warm_ipopt_options: dict | None = None,
                 model: str = "appendix", integrator: str = "euler"):
        if model not in ("appendix", "matched"):
            raise ValueError(f"model must be 'appendix' (the reduced model) or 'matched', got {model!r}")
        if integrator not in ("euler", "rk4"):
            raise ValueError(f"integrator must be 'euler' (problem (15)) or 'rk4', got {integrator!r}")
        self.integrator = integrator
        self._step_fn = models.euler_step if integrator == "euler" else models.rk4_step
        # The reduced model ([model]: parameters, Delta, Gamma_3, obstacles), or the full system's (matched).
        self.task = task_lib.load(task).reduced(matched=model == "matched")
        self.model_kind = model
        self.config = config if config is not None else MPCConfig.from_task(self.task)
        self.horizon = int(horizon if horizon is not None else self.config.horizon)
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        # The planning model's parameters: from_task(task) would re-apply [model] (the reduced model's
        # mass, inertia, arm, drag) to the full task, so the matched planner asks for them explicitly.
        self.model = models.from_task(self.task, matched=model == "matched")
        self.n = self.task.state_dim
        self.boxes = obstacle_boxes(self.task, self.config)
        self.M = len(self.boxes)
        self._max_iter = int(max_iter if max_iter is not None else self.config.max_iter)
        self._warm_max_iter = int(warm_max_iter if warm_max_iter is not None else self.config.policy.max_iter)
        self._extra_options = dict(ipopt_options or {})
        self._warm_options = dict(warm_ipopt_options or {})
        self._build()

    def step(self, s, a):
        """One step of the planning model's discretisation (Euler, or RK4 for ``integrator = "rk4"``)."""
        return self._step_fn(self.model, s, a, self.task.dt)

    # ------------------------------------------------------------------------------------------
    def _build(self) -> None:
        task, cfg, H, n, M = self.task, self.config, self.horizon, self.n, self.M
        pos = self._pos = list(task.robot.position_index)
        ang = self._ang = task.robot.angle_index
        X = ca.SX.sym("s", n, H + 1)
        U = ca.SX.sym("a", 2, H)
        L = ca.SX.sym("lam", 4 * M, H + 1)
        s_init = ca.SX.sym("s_init", n)
        c = ca.SX.sym("c", H + 1)      # state-cost weights  gamma^(k+1) (scaled; 0 past the active horizon)
        r = ca.SX.sym("r", H)          # input-cost weights  1 (scaled; 0 past the active horizon)
        self._nx, self._nu, self._nl = n * (H + 1), 2 * H, 4 * M * (H + 1)
        w = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(L))

        q = ca.DM(np.diag(cfg.position_weight))
        rm = ca.DM(np.diag(cfg.action_weight))
        p_ref = ca.DM(cfg.reference)
        cost = 0
        for k in range(H + 1):
            e = X[pos, k] - p_ref
            cost += c[k] * ca.mtimes([e.T, q, e])
            if k < H:
                cost += r[k] * ca.mtimes([U[:, k].T, rm, U[:, k]])

        g = [X[:, 0] - s_init]
        for k in range(H):
            g.append(X[:, k + 1] - self.step(X[:, k], U[:, k]))
        b = [np.array([-lo[0], hi[0], -lo[1], hi[1]]) for lo, hi in self.boxes]
        for k in range(H + 1):
            for m in range(M):
                lam = L[4 * m:4 * m + 4, k]
                g.append(ca.dot(ca.mtimes(ca.DM(_A), X[pos, k]) - ca.DM(b[m]), lam))
                g.append((lam[1] - lam[0]) ** 2 + (lam[3] - lam[2]) ** 2)
        goal = task.goal
        # Gamma_3: box parts are bounds on s_K; a disc and a free-heading window are constraints, written
        # for every step k and switched on (through lbg/ubg) only at the active horizon K.
        self._angle_as_bound = goal.angle_center is not None and bool(
            np.isfinite(cfg.state_low[ang]) and np.isfinite(cfg.state_high[ang])
            and cfg.state_high[ang] - cfg.state_low[ang] < 2 * np.pi)
        goal_lb, goal_ub = [], []
        if goal.is_disc:
            goal_lb.append(-np.inf)
            goal_ub.append(goal.radius ** 2)
        if goal.angle_center is not None and not self._angle_as_bound:
            goal_lb.append(float(np.cos(goal.angle_tolerance)))   # |wrap(theta - c)| <= tol, smoothly
            goal_ub.append(np.inf)
        self._goal_lb, self._goal_ub = np.array(goal_lb), np.array(goal_ub)
        self._n_goal = len(goal_lb)
        for k in range(H + 1):
            if goal.is_disc:
                g.append(ca.sumsqr(X[pos, k] - ca.DM(goal.center)))
            if goal.angle_center is not None and not self._angle_as_bound:
                g.append(ca.cos(X[ang, k] - goal.angle_center))
        g = ca.vertcat(*g)
        self._ng = int(g.numel())
        self._i_dyn = n
        self._i_obs = n + n * H
        self._i_goal = self._i_obs + 2 * M * (H + 1)

        nlp = {"x": w, "p": ca.vertcat(s_init, c, r), "f": cost, "g": g}
        base = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": cfg.tol,
                "ipopt.linear_solver": "mumps"}
        base.update(self._extra_options)
        self._cold = ca.nlpsol("mpc_cold", "ipopt", nlp, {**base, "ipopt.max_iter": self._max_iter})
        warm_opts = {**base, "ipopt.max_iter": self._warm_max_iter, "ipopt.warm_start_init_point": "yes",
                     "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_slack_bound_push": 1e-6,
                     "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.mu_strategy": "adaptive"}
        warm_opts.update(self._extra_options)
        warm_opts.update(self._warm_options)
        self._warm = ca.nlpsol("mpc_warm", "ipopt", nlp, warm_opts)
        self._problems: dict[int, tuple] = {}

    def _problem(self, K: int, free_steps: int = 0):
        """Weights and bounds that make the NLP problem (15) with horizon ``K <= H``: steps past K get
        no cost, no constraints, fixed inputs and zero duals (IPOPT removes fixed variables), so the
        first K steps solve exactly the K-step problem. ``free_steps = j`` switches off S~ and the
        obstacle constraints at steps k < j (closed loop only: those positions are fixed by s_0)."""
        key = (K, free_steps)
        if key in self._problems:
            return self._problems[key]
        task, cfg, H, n, M = self.task, self.config, self.horizon, self.n, self.M
        if not 1 <= K <= H:
            raise ValueError(f"horizon must be in 1..{H}, got {K}")
        # Scale 1 / (gamma^(K+1) max Q): the minimiser is unchanged, IPOPT's objective stays O(1)
        # (gamma^141 Q = 7e9 for the quadrotor otherwise).
        scale = 1.0 / (cfg.growth ** (K + 1) * max(float(np.max(cfg.position_weight)), 1e-12))
        c = np.zeros(H + 1)
        c[:K + 1] = cfg.growth ** (np.arange(K + 1) + 1.0) * scale
        r = np.zeros(H)
        r[:K] = scale
        x_low = np.tile(cfg.state_low, (H + 1, 1))
        x_high = np.tile(cfg.state_high, (H + 1, 1))
        x_low[K + 1:], x_high[K + 1:] = -np.inf, np.inf
        if not 0 <= free_steps <= K:
            raise ValueError(f"free_steps must be in 0..{K}, got {free_steps}")
        x_low[:free_steps], x_high[:free_steps] = -np.inf, np.inf
        goal, pos, ang = task.goal, self._pos, self._ang
        if not goal.is_disc:
            x_low[K, pos] = np.maximum(x_low[K, pos], goal.low)
            x_high[K, pos] = np.minimum(x_high[K, pos], goal.high)
        if self._angle_as_bound:
            x_low[K, ang] = max(x_low[K, ang], goal.angle_center - goal.angle_tolerance)
            x_high[K, ang] = min(x_high[K, ang], goal.angle_center + goal.angle_tolerance)
        mid = 0.5 * (task.action_low + task.action_high)
        u_low, u_high = np.tile(task.action_low, (H, 1)), np.tile(task.action_high, (H, 1))
        u_low[K:], u_high[K:] = mid, mid
        l_high = np.full((H + 1, 4 * M), np.inf)
        l_high[K + 1:] = 0.0
        lbx = np.concatenate([x_low.ravel(), u_low.ravel(), np.zeros(self._nl)])
        ubx = np.concatenate([x_high.ravel(), u_high.ravel(), l_high.ravel()])
        obs_lb = np.tile([cfg.d_min, -np.inf], (H + 1, M))
        obs_ub = np.tile([np.inf, 1.0], (H + 1, M))
        obs_lb[K + 1:], obs_ub[K + 1:] = -np.inf, np.inf
        obs_lb[:free_steps], obs_ub[:free_steps] = -np.inf, np.inf
        goal_lb = np.full((H + 1, self._n_goal), -np.inf)
        goal_ub = np.full((H + 1, self._n_goal), np.inf)
        goal_lb[K], goal_ub[K] = self._goal_lb, self._goal_ub
        lbg = np.concatenate([np.zeros(n * (H + 1)), obs_lb.ravel(), goal_lb.ravel()])
        ubg = np.concatenate([np.zeros(n * (H + 1)), obs_ub.ravel(), goal_ub.ravel()])
        self._problems[key] = (np.concatenate([c, r]), scale, lbx, ubx, lbg, ubg)
        return self._problems[key]

    # ------------------------------------------------------------------------------------------
    def _unpack(self, w: np.ndarray):
        H, n, M = self.horizon, self.n, self.M
        X = w[:self._nx].reshape(H + 1, n)
        U = w[self._nx:self._nx + self._nu].reshape(H, 2)
        L = w[self._nx + self._nu:].reshape(H + 1, M, 4)
        return X, U, L

    def _pack(self, X, U, L) -> np.ndarray:
        return np.concatenate([np.asarray(X).ravel(), np.asarray(U).ravel(), np.asarray(L).ravel()])

    def _fill_tail(self, X, U, L, K: int) -> None:
        """Past step K: inputs at the fixed mid value, duals 0, states rolled out (in place)."""
        mid = 0.5 * (self.task.action_low + self.task.action_high)
        U[K:] = mid
        L[K + 1:] = 0.0
        for k in range(K, self.horizon):
            X[k + 1] = self.step(X[k], U[k])

    def initial_guess(self, s0: np.ndarray, horizon: int | None = None, waypoints: np.ndarray | None = None) -> np.ndarray:
        """Cold-start guess: a path from ``p0`` through ``guess_waypoints`` to ``p_ref`` at uniform speed,
        its heading / finite-difference velocities, hover or path-following inputs, and for each
        obstacle the dual ``lambda = e_i`` of its most separating face."""
        task, cfg, H, n = self.task, self.config, self.horizon, self.n
        K = H if horizon is None else int(horizon)
        pos = self._pos
        s0 = np.asarray(s0, dtype=float)
        waypoints = cfg.guess_waypoints if waypoints is None else np.asarray(waypoints, dtype=float).reshape(-1, 2)
        pts = np.vstack([s0[pos], waypoints, cfg.reference])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        t = np.linspace(0.0, arc[-1], K + 1)
        path = np.stack([np.interp(t, arc, pts[:, 0]), np.interp(t, arc, pts[:, 1])], axis=1)
        X = np.tile(s0, (H + 1, 1))
        X[:K + 1, pos] = path
        vel = np.gradient(path, task.dt, axis=0) if K > 1 else np.zeros_like(path)
        U = np.tile(0.5 * (task.action_low + task.action_high), (H, 1))
        if task.robot.name == "car":
            heading = np.arctan2(vel[:, 1], vel[:, 0])
            heading = np.unwrap(np.concatenate([[s0[2]], heading[1:]]))
            X[:K + 1, 2] = heading
            U[:K, 0] = np.linalg.norm(vel[:-1], axis=1)
            U[:K, 1] = np.diff(heading) / task.dt
        else:
            X[:K + 1, 1], X[:K + 1, 3] = vel[:, 0], vel[:, 1]
            X[0, [1, 3]] = s0[[1, 3]]
            U[:] = 0.5 * task.params["mass"] * task.params["gravity"]   # hover
        U = np.clip(U, task.action_low, task.action_high)
        X = np.clip(X, cfg.state_low, cfg.state_high)
        X[0] = s0
        L = self.dual_guess(X[:, pos])
        self._fill_tail(X, U, L, K)
        return self._pack(X, U, L)

    def dual_guess(self, positions: np.ndarray) -> np.ndarray:
        """``(K, M, 4)``: for each point and obstacle, the unit dual of its most separating face."""
        b = np.array([[-lo[0], hi[0], -lo[1], hi[1]] for lo, hi in self.boxes]).reshape(-1, 4)   # (M, 4)
        slack = (positions @ _A.T)[:, None, :] - b[None]                                        # (K, M, 4)
        L = np.zeros_like(slack)
        np.put_along_axis(L, np.argmax(slack, axis=-1)[..., None], 1.0, axis=-1)
        return L

    def shifted(self, result: MPCResult, shift: int = 1, horizon: int | None = None):
        """Primal-dual start for horizon ``horizon`` (default: the result's) from a previous solution
        advanced by ``shift`` steps: inputs held and states extrapolated with the planning model at the
        end, duals and multipliers shifted block-wise, the terminal multipliers moved to the new K."""
        H, n, M = self.horizon, self.n, self.M
        K_old = result.horizon
        K = K_old if horizon is None else int(horizon)
        shift = int(np.clip(shift, 0, K_old))
        X, U, L = (a.copy() for a in self._unpack(result._w))

        def sh(blocks, pad_last=True):
            if not shift:
                return blocks
            pad = blocks[-1:] if pad_last else np.zeros_like(blocks[-1:])
            return np.concatenate([blocks[shift:], np.repeat(pad, shift, axis=0)])

        # Primal: steps 0..K_old-shift come from the old plan; beyond, hold the last input.
        X, U, L = sh(X), sh(U), sh(L)
        k_end = K_old - shift       # last planned step of the old plan, re-indexed
        if K > k_end:
            U[k_end:K] = result._w[self._nx:self._nx + self._nu].reshape(H, 2)[K_old - 1]
            for k in range(k_end, K):
                X[k + 1] = self.step(X[k], U[k])
            L[k_end + 1:K + 1] = L[k_end]
        self._fill_tail(X, U, L, K)
        w0 = self._pack(X, U, L)

        lx = result._lam_x
        lam_x = np.concatenate([sh(lx[:self._nx].reshape(H + 1, n), False).ravel(),
                                sh(lx[self._nx:self._nx + self._nu].reshape(H, 2), False).ravel(),
                                sh(lx[self._nx + self._nu:].reshape(H + 1, 4 * M), False).ravel()])
        lg = result._lam_g
        dyn = sh(lg[self._i_dyn:self._i_obs].reshape(H, n), False)
        obs = sh(lg[self._i_obs:self._i_goal].reshape(H + 1, 2 * M), False)
        goal_old = lg[self._i_goal:].reshape(H + 1, self._n_goal)
        goal = np.zeros_like(goal_old)
        goal[K] = goal_old[K_old]
        lam_g = np.concatenate([lg[:self._i_dyn], dyn.ravel(), obs.ravel(), goal.ravel()])
        return w0, lam_x, lam_g

    # ------------------------------------------------------------------------------------------
    def solve(self, s0, warm: MPCResult | None = None, shift: int = 1, horizon: int | None = None,
              guess: np.ndarray | None = None, free_steps: int = 0) -> MPCResult:
        """Solve problem (15) from ``s0`` with horizon ``horizon`` (default: the configured H; a shorter
        one is exactly the K-step problem, used by the shrinking-horizon policy). Cold-starts from
        ``guess`` or the heuristic guess, or warm-starts from ``warm`` shifted by ``shift`` steps. Never
        raises on a solver failure: the result carries IPOPT's return status and ``success=False``.
        ``free_steps`` > 0 drops S~ and the obstacle constraints of the first steps (see ``_problem``)."""
        s0 = np.asarray(s0, dtype=float).reshape(self.n)
        if not np.all(np.isfinite(s0)):
            raise ValueError(f"initial state must be finite, got {s0.tolist()}")
        K = self.horizon if horizon is None else int(horizon)
        weights, scale, lbx, ubx, lbg, ubg = self._problem(K, int(free_steps))
        args = dict(p=np.concatenate([s0, weights]), lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
        if warm is not None:
            w0, lam_x0, lam_g0 = self.shifted(warm, shift, K)
            w0[:self.n] = s0
            solver = self._warm
            args.update(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0)
        else:
            w0 = guess if guess is not None else self.initial_guess(s0, K)
            solver = self._cold
            args.update(x0=w0)
        t0 = time.perf_counter()
        sol = solver(**args)
        stats = solver.stats()
        attempts = [str(stats.get("return_status", "unknown"))]
        iterations = int(stats.get("iter_count", -1))
        if warm is None and guess is None and not stats.get("success", False):
            # Cold start failed: try the task's alternative guesses (other ways around the obstacles).
            for waypoints in self.config.guess_alternatives:
                args.update(x0=self.initial_guess(s0, K, waypoints))
                sol = solver(**args)
                stats = solver.stats()
                attempts.append(str(stats.get("return_status", "unknown")))
                iterations += int(stats.get("iter_count", 0))
                if stats.get("success", False):
                    break
        elapsed = time.perf_counter() - t0
        w = np.array(sol["x"]).ravel()
        X, U, L = self._unpack(w)
        g = np.array(sol["g"]).ravel()
        viol = max(float(np.max(lbg - g, initial=0.0)), float(np.max(g - ubg, initial=0.0)),
                   float(np.max(lbx - w, initial=0.0)), float(np.max(w - ubx, initial=0.0)))
        return MPCResult(
            status=str(stats.get("return_status", "unknown")), success=bool(stats.get("success", False)),
            states=X[:K + 1].copy(), actions=U[:K].copy(), lambdas=L[:K + 1].copy(),
            cost=float(sol["f"]) / scale, solve_time=elapsed,
            iterations=iterations, initial_state=s0, warm=warm is not None,
            max_violation=viol, attempts=attempts, _w=w, _lam_x=np.array(sol["lam_x"]).ravel(), _lam_g=np.array(sol["lam_g"]).ravel(),
        )

    # ------------------------------------------------------------------------------------------
    def plan_clearance(self, result: MPCResult) -> np.ndarray:
        """Distance ``(H+1, M)`` of each planned position to each MPC obstacle box."""
        return box_distance(self.task.position(result.states), self.boxes)

    def in_terminal_set(self, state: np.ndarray, tol: float = 1e-6) -> bool:
        """Whether a state lies in Gamma_3 (the task's goal region), up to ``tol``."""
        goal, task = self.task.goal, self.task
        p = task.position(state)
        if goal.is_disc:
            inside = np.linalg.norm(p - goal.center) <= goal.radius + tol
        else:
            inside = bool(np.all(p >= goal.low - tol) and np.all(p <= goal.high + tol))
        if goal.angle_center is not None:
            err = float(task_lib.wrap_angle(task.angle(state) - goal.angle_center))
            inside = inside and abs(err) <= goal.angle_tolerance + tol
        return bool(inside)
