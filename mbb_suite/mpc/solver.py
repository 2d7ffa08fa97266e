"""Appendix problem (15) as one CasADi NLP solved by IPOPT.

Decision vector ``w = [s_0..s_H, a_0..a_{H-1}, lambda_0^(1..M)..lambda_H^(1..M)]`` (step-major), the
initial state is the NLP parameter. Constraints, in this order (the order matters for shifting the
multipliers of a warm start):

1. ``s_0 = s_initial``;
2. Euler dynamics ``s_{k+1} = s_k + T_s f(s_k, a_k)``, k = 0..H-1, with ``T_s = task.dt``;
3. for every step k = 0..H and obstacle m: ``(A p_k - b)^T lambda_k^(m) >= d_min`` and
   ``||A^T lambda_k^(m)||_2^2 <= 1`` (the squared norm: same set, smooth at 0);
4. the nonlinear part of the terminal set Gamma_3 (car: goal disc and heading window
   ``cos(theta_H - theta_g) >= cos(tol)``).

Simple bounds carry Delta (``a_k``), S~ (``s_k``), ``lambda >= 0`` and the box parts of Gamma_3.
The NLP is built once per (task, horizon); each solve only passes ``s_initial`` and the initial guess.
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
    solve_time: float         # wall-clock seconds of the IPOPT call
    iterations: int
    initial_state: np.ndarray
    warm: bool                # whether the solve started from a previous solution
    max_violation: float      # largest constraint / bound violation of the returned point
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
                 ipopt_options: dict | None = None):
        self.task = task_lib.load(task)
        self.config = config if config is not None else MPCConfig.from_task(self.task)
        self.horizon = int(horizon if horizon is not None else self.config.horizon)
        if self.horizon < 1:
            raise ValueError(f"horizon must be >= 1, got {self.horizon}")
        self.model = models.from_task(self.task)
        self.n = self.task.state_dim
        self.boxes = obstacle_boxes(self.task, self.config)
        self.M = len(self.boxes)
        self._max_iter = int(max_iter if max_iter is not None else self.config.max_iter)
        self._warm_max_iter = int(warm_max_iter if warm_max_iter is not None else self.config.policy.max_iter)
        self._extra_options = dict(ipopt_options or {})
        self._build()

    # ------------------------------------------------------------------------------------------
    def _build(self) -> None:
        task, cfg, H, n, M = self.task, self.config, self.horizon, self.n, self.M
        pos = list(task.robot.position_index)
        ang = task.robot.angle_index
        X = ca.SX.sym("s", n, H + 1)
        U = ca.SX.sym("a", 2, H)
        L = ca.SX.sym("lam", 4 * M, H + 1)
        s_init = ca.SX.sym("s_init", n)
        self._nx, self._nu, self._nl = n * (H + 1), 2 * H, 4 * M * (H + 1)
        w = ca.vertcat(ca.vec(X), ca.vec(U), ca.vec(L))

        # Cost of Eq. (15); the constant scale 1 / (gamma^(H+1) max Q) leaves the minimiser unchanged and
        # keeps IPOPT's objective O(1) (gamma^141 Q = 7e9 for the quadrotor otherwise).
        q = ca.DM(np.diag(cfg.position_weight))
        r = ca.DM(np.diag(cfg.action_weight))
        p_ref = ca.DM(cfg.reference)
        self._cost_scale = 1.0 / (cfg.growth ** (H + 1) * max(float(np.max(cfg.position_weight)), 1e-12))
        cost = 0
        for k in range(H):
            e = X[pos, k] - p_ref
            cost += cfg.growth ** (k + 1) * ca.mtimes([e.T, q, e]) + ca.mtimes([U[:, k].T, r, U[:, k]])
        e = X[pos, H] - p_ref
        cost += cfg.growth ** (H + 1) * ca.mtimes([e.T, q, e])

        g, lbg, ubg = [], [], []
        g.append(X[:, 0] - s_init)
        lbg += [0.0] * n
        ubg += [0.0] * n
        for k in range(H):
            g.append(X[:, k + 1] - models.euler_step(self.model, X[:, k], U[:, k], task.dt))
            lbg += [0.0] * n
            ubg += [0.0] * n
        b = [np.array([-lo[0], hi[0], -lo[1], hi[1]]) for lo, hi in self.boxes]
        for k in range(H + 1):
            p = X[pos, k]
            for m in range(M):
                lam = L[4 * m:4 * m + 4, k]
                g.append(ca.dot(ca.mtimes(ca.DM(_A), p) - ca.DM(b[m]), lam))
                g.append((lam[1] - lam[0]) ** 2 + (lam[3] - lam[2]) ** 2)
                lbg += [cfg.d_min, -np.inf]
                ubg += [np.inf, 1.0]
        self._n_term = 0
        goal = task.goal
        x_low = np.tile(cfg.state_low, (H + 1, 1))
        x_high = np.tile(cfg.state_high, (H + 1, 1))
        if goal.is_disc:
            g.append(ca.sumsqr(X[pos, H] - ca.DM(goal.center)))
            lbg.append(-np.inf)
            ubg.append(goal.radius ** 2)
            self._n_term += 1
        else:
            x_low[H, pos] = np.maximum(x_low[H, pos], goal.low)
            x_high[H, pos] = np.minimum(x_high[H, pos], goal.high)
        if goal.angle_center is not None:
            lo, hi = goal.angle_center - goal.angle_tolerance, goal.angle_center + goal.angle_tolerance
            if np.isfinite(cfg.state_low[ang]) and np.isfinite(cfg.state_high[ang]) and \
                    cfg.state_high[ang] - cfg.state_low[ang] < 2 * np.pi:
                # A bounded angle (quadrotor pitch): the window is a plain bound.
                x_low[H, ang] = max(x_low[H, ang], lo)
                x_high[H, ang] = min(x_high[H, ang], hi)
            else:
                # A free heading (car): the wrapped window |wrap(theta - c)| <= tol, smoothly.
                g.append(ca.cos(X[ang, H] - goal.angle_center))
                lbg.append(float(np.cos(goal.angle_tolerance)))
                ubg.append(np.inf)
                self._n_term += 1
        self._ng = int(sum(int(gi.numel()) for gi in g))
        g = ca.vertcat(*g)

        lbx = np.concatenate([x_low.ravel(), np.tile(task.action_low, H), np.zeros(self._nl)])
        ubx = np.concatenate([x_high.ravel(), np.tile(task.action_high, H), np.full(self._nl, np.inf)])
        self._lbx, self._ubx = lbx, ubx
        self._lbg, self._ubg = np.array(lbg), np.array(ubg)

        nlp = {"x": w, "p": s_init, "f": cost * self._cost_scale, "g": g}
        base = {"print_time": False, "ipopt.print_level": 0, "ipopt.sb": "yes", "ipopt.tol": cfg.tol,
                "ipopt.linear_solver": "mumps"}
        base.update(self._extra_options)
        self._cold = ca.nlpsol("mpc_cold", "ipopt", nlp, {**base, "ipopt.max_iter": self._max_iter})
        warm_opts = {**base, "ipopt.max_iter": self._warm_max_iter, "ipopt.warm_start_init_point": "yes",
                     "ipopt.warm_start_bound_push": 1e-6, "ipopt.warm_start_slack_bound_push": 1e-6,
                     "ipopt.warm_start_mult_bound_push": 1e-6, "ipopt.mu_init": 1e-4}
        warm_opts.update(self._extra_options)
        self._warm = ca.nlpsol("mpc_warm", "ipopt", nlp, warm_opts)
        self._g_fun = ca.Function("g", [w, s_init], [g])

    # ------------------------------------------------------------------------------------------
    def _unpack(self, w: np.ndarray):
        H, n, M = self.horizon, self.n, self.M
        X = w[:self._nx].reshape(H + 1, n)
        U = w[self._nx:self._nx + self._nu].reshape(H, 2)
        L = w[self._nx + self._nu:].reshape(H + 1, M, 4)
        return X, U, L

    def _pack(self, X, U, L) -> np.ndarray:
        return np.concatenate([np.asarray(X).ravel(), np.asarray(U).ravel(), np.asarray(L).ravel()])

    def initial_guess(self, s0: np.ndarray) -> np.ndarray:
        """Cold-start guess: a path from ``p0`` through ``guess_waypoints`` to ``p_ref`` at uniform speed,
        its heading / finite-difference velocities, hover or path-following inputs, and for each
        obstacle the dual ``lambda = e_i`` of its most separating face."""
        task, cfg, H, n = self.task, self.config, self.horizon, self.n
        pos = list(task.robot.position_index)
        s0 = np.asarray(s0, dtype=float)
        pts = np.vstack([s0[pos], cfg.guess_waypoints, cfg.reference])
        seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        t = np.linspace(0.0, arc[-1], H + 1)
        path = np.stack([np.interp(t, arc, pts[:, 0]), np.interp(t, arc, pts[:, 1])], axis=1)
        X = np.tile(s0, (H + 1, 1))
        X[:, pos] = path
        vel = np.gradient(path, task.dt, axis=0) if H > 1 else np.zeros_like(path)
        U = np.tile(0.5 * (task.action_low + task.action_high), (H, 1))
        if task.robot.name == "car":
            heading = np.arctan2(vel[:, 1], vel[:, 0])
            heading = np.unwrap(np.concatenate([[s0[2]], heading[1:]]))
            X[:, 2] = heading
            U[:, 0] = np.linalg.norm(vel[:-1], axis=1)
            U[:, 1] = np.diff(heading) / task.dt
        else:
            X[:, 1], X[:, 3] = vel[:, 0], vel[:, 1]
            X[0, [1, 3]] = s0[[1, 3]]
            hover = 0.5 * task.params["mass"] * task.params["gravity"]
            U[:] = hover
        U = np.clip(U, task.action_low, task.action_high)
        X = np.clip(X, cfg.state_low, cfg.state_high)
        L = self.dual_guess(X[:, pos])
        return self._pack(X, U, L)

    def dual_guess(self, positions: np.ndarray) -> np.ndarray:
        """``(H+1, M, 4)``: for each point and obstacle, the unit dual of its most separating face."""
        b = np.array([[-lo[0], hi[0], -lo[1], hi[1]] for lo, hi in self.boxes])   # (M, 4)
        slack = positions @ _A.T                                                     # (K, 4)
        slack = slack[:, None, :] - b[None]                                          # (K, M, 4)
        L = np.zeros_like(slack)
        idx = np.argmax(slack, axis=-1)
        np.put_along_axis(L, idx[..., None], 1.0, axis=-1)
        return L

    def shifted(self, result: MPCResult, shift: int = 1):
        """The previous solution advanced by ``shift`` steps (last input held, last state extrapolated
        with the Euler model, duals and multipliers shifted block-wise)."""
        H, n, M = self.horizon, self.n, self.M
        if result.horizon != H:
            raise ValueError(f"result has horizon {result.horizon}, this solver {H}")
        X, U, L = (a.copy() for a in self._unpack(result._w))
        shift = int(np.clip(shift, 0, H))
        if shift:
            U = np.concatenate([U[shift:], np.repeat(U[-1:], shift, axis=0)])
            tail = [X[-1]]
            for j in range(shift):
                tail.append(models.euler_step(self.model, tail[-1], U[H - shift + j], self.task.dt))
            X = np.concatenate([X[shift:], np.array(tail[1:])])
            L = np.concatenate([L[shift:], np.repeat(L[-1:], shift, axis=0)])
        w0 = self._pack(X, U, L)

        def shift_blocks(v, size, count):
            blocks = v.reshape(count, size)
            return np.concatenate([blocks[shift:], np.repeat(blocks[-1:], shift, axis=0)]).ravel() if shift else v

        lx = result._lam_x
        lam_x = np.concatenate([shift_blocks(lx[:self._nx], n, H + 1),
                                shift_blocks(lx[self._nx:self._nx + self._nu], 2, H),
                                shift_blocks(lx[self._nx + self._nu:], 4 * M, H + 1)])
        lg = result._lam_g
        i0, i1 = n, n + n * H
        i2 = i1 + 2 * M * (H + 1)
        lam_g = np.concatenate([lg[:i0], shift_blocks(lg[i0:i1], n, H), shift_blocks(lg[i1:i2], 2 * M, H + 1),
                                lg[i2:]])
        return w0, lam_x, lam_g

    # ------------------------------------------------------------------------------------------
    def solve(self, s0, warm: MPCResult | None = None, shift: int = 1, guess: np.ndarray | None = None) -> MPCResult:
        """Solve problem (15) from ``s0``. Never raises on a solver failure: the returned result carries
        IPOPT's return status, ``success=False`` and whatever point IPOPT stopped at."""
        s0 = np.asarray(s0, dtype=float).reshape(self.n)
        if not np.all(np.isfinite(s0)):
            raise ValueError(f"initial state must be finite, got {s0.tolist()}")
        args = dict(p=s0, lbx=self._lbx, ubx=self._ubx, lbg=self._lbg, ubg=self._ubg)
        if warm is not None:
            w0, lam_x0, lam_g0 = self.shifted(warm, shift)
            w0[:self.n] = s0
            solver = self._warm
            args.update(x0=w0, lam_x0=lam_x0, lam_g0=lam_g0)
        else:
            w0 = guess if guess is not None else self.initial_guess(s0)
            solver = self._cold
            args.update(x0=w0)
        t0 = time.perf_counter()
        sol = solver(**args)
        elapsed = time.perf_counter() - t0
        stats = solver.stats()
        w = np.array(sol["x"]).ravel()
        X, U, L = self._unpack(w)
        g = np.array(sol["g"]).ravel()
        viol = max(float(np.max(np.maximum(self._lbg - g, 0.0), initial=0.0)),
                   float(np.max(np.maximum(g - self._ubg, 0.0), initial=0.0)),
                   float(np.max(np.maximum(self._lbx - w, 0.0), initial=0.0)),
                   float(np.max(np.maximum(w - self._ubx, 0.0), initial=0.0)))
        return MPCResult(
            status=str(stats.get("return_status", "unknown")), success=bool(stats.get("success", False)),
            states=X, actions=U, lambdas=L, cost=float(sol["f"]) / self._cost_scale, solve_time=elapsed,
            iterations=int(stats.get("iter_count", -1)), initial_state=s0, warm=warm is not None,
            max_violation=viol, _w=w, _lam_x=np.array(sol["lam_x"]).ravel(), _lam_g=np.array(sol["lam_g"]).ravel(),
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
