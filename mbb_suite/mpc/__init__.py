"""Model predictive control of the MBB appendix (Sec. C): problem (15) with CasADi + IPOPT.

* :class:`MPCConfig` -- the ``[mpc]`` table of a task file (every number of problem (15));
* :class:`MPCSolver` -- problem (15) built once per task; ``solve(s0)`` (cold) or
  ``solve(s0, warm=previous)`` (shifted warm start); returns an :class:`MPCResult` with IPOPT's
  status, never raising on a solver failure;
* :class:`MPCPolicy` -- shrinking/receding-horizon policy for the gym envs, ``policy(obs) -> [-1, 1]^2``;
* :func:`add_mpc_parser` / :func:`run_mpc` -- ``mbb-suite mpc --task T --n N --seed S --out PATH``.
"""

from mbb_suite.mpc.config import MPCConfig, PolicyConfig
from mbb_suite.mpc.data import add_mpc_parser, run_mpc, sample_starts, save_dataset, solve_starts
from mbb_suite.mpc.policy import MPCPolicy, PolicyStep, get_solver
from mbb_suite.mpc.solver import MPCResult, MPCSolver, box_distance, obstacle_boxes

__all__ = ["MPCConfig", "PolicyConfig", "MPCSolver", "MPCResult", "MPCPolicy", "PolicyStep", "get_solver",
           "box_distance", "obstacle_boxes", "sample_starts", "solve_starts", "save_dataset",
           "add_mpc_parser", "run_mpc"]
