"""Grid value iteration on a task's reduced model: the model-based value function V^M (D6, D7a).

The solver works on a regular N-D grid over the reduced state (car ``[x, y, theta]``, quadrotor
``[x, vx, z, vz, phi, omega]``, axes in the task's state order, so ``V^M(obs[:D])`` is a direct
lookup). Everything it needs comes from the task file: the ``[vi]`` table (grid, actions, time step,
margin, mode, tolerance; validated here) and the task's regions, obstacles and rewards.

Backup (semi-Lagrangian). For a grid node ``s`` and an action ``a`` of the action grid, the reduced
model is integrated over one VI step ``Δt`` in ``substeps`` equal sub-steps (Euler or RK4, action
held). After every sub-step the events are tested in the D5 order
(collision → tilt → goal → trap): collision is the robot's reference point inside an obstacle grown by
``margin`` or closer than ``margin`` to (or beyond) the arena boundary; tilt is ``|angle| > tilt_angle``;
goal and trap are the task's :class:`~mbb_suite.task.Region` sets. The first event at sub-step ``j``
ends the branch with ``Q = γ^(j Δt / (substeps dt)) · reward[event]``. Without an event,
``Q = γ^(Δt/dt) · V(s')`` with ``V(s')`` the multilinear interpolation of the grid (periodic on the
``periodic`` axes, e.g. the car heading; an ordinary axis clamps ``s'`` to the grid edge: states
beyond the arena are collisions already, so clamping only happens on velocity axes or a grid that is
smaller than the arena). ``γ`` is the RL discount per env step and ``dt`` the env control period, so
V^M is in env reward units and env time (D6). Grid nodes where an event holds are terminal and keep
the event's reward. ``max`` takes ``max_a Q``; ``boltzmann`` (the paper's) takes ``Σ_a p_a Q_a`` with
``p_a ∝ exp(Q_a / (100 τ))``.

Overriding D6. The optional ``[vi] discount_per_backup = d`` (in (0, 1]) replaces ``γ^(Δt/dt)`` by
``d`` per backup, as the reference code did (0.93 per 0.6 s car backup); an event at sub-step ``j``
is then discounted ``d^(j / substeps)``, the same fraction of the backup. Such an artifact records
``discount_override: true`` (and still the γ it is meant to be used with): :func:`load` with a
``gamma`` refuses it (``ValueError`` naming ``discount_per_backup``) unless called with
``discount_override=True``.

Conventions worth knowing: a terminal node holds the reward itself, so a state ``k`` env steps before
an event gets ``γ^k R`` (the env's return is ``γ^(k-1) R``: V^M is low by one factor γ ≈ 0.2 %). The
env's timeout is not modelled (infinite horizon).

Sweeps are Gauss-Seidel over blocks of states (each block is one vectorised numba backup over all of
its states and actions; the block order alternates every sweep). When a sweep changes no value by
``tolerance`` or more, one synchronous (Jacobi) backup of the whole grid measures the Bellman residual
``max |T V − V|``; the solve stops when that is below ``tolerance`` too, and the residual is saved.

Artifacts are ``.npz`` files (written atomically) holding the axes, the values, the node events, the
convergence history and JSON metadata, which records ``payload_sha256``, the sha256 of every array but
``metadata`` (:func:`npz_sha256`); :func:`load` refuses an artifact of another task hash or γ, a
truncated file and a checksum mismatch (``ValueError`` naming the file), and loads one without a
checksum (older files) with a warning. ``mbb-suite vi`` writes ``<data>/vi_<task>.npz`` by default,
``<data>`` being ``$MBB_DATA`` if set, else ``./data``; it never replaces the shipped
``baselines/vi_<task>.npz`` unless given ``--out`` there and ``--force``.

Layout (the package face only re-exports; each module reads whole):

* :mod:`~mbb_suite.vi.grid` -- :class:`Grid`, the regular grid and the coordinates the interpolation reads;
* :mod:`~mbb_suite.vi.settings` -- :class:`VISettings`, the ``[vi]`` table validated (:func:`read_settings`);
* :mod:`~mbb_suite.vi.backup` -- events (:func:`classify`), one step of the reduced model from every
  node for every action, the discount (:func:`discounting`);
* :mod:`~mbb_suite.vi.solver` -- the sweep loop (:func:`solve`) and :func:`bellman_residual`;
* :mod:`~mbb_suite.vi.artifact` -- :class:`VIResult` and the ``.npz`` format (:func:`save`, :func:`load`,
  checksums, :func:`save_npz`, :func:`read_npz_artifact`);
* :mod:`~mbb_suite.vi.policy` -- :func:`greedy_policy`;
* :mod:`~mbb_suite.vi.cli` -- ``mbb-suite vi`` (:func:`add_vi_parser`, :func:`run_vi`);
* :mod:`~mbb_suite.vi._kernels` -- the numba kernels (interpolation, backup, Q values).
"""

from mbb_suite.vi import _kernels  # noqa: F401
from mbb_suite.vi.artifact import (CHECKSUM_KEY, FORMAT_VERSION, VIResult, _check, check_discount, load,  # noqa: F401
                                   npz_sha256, read_npz, read_npz_artifact, save, save_npz, verify_checksum)
from mbb_suite.vi.backup import (COLLISION, EVENTS, GOAL, NONE, TILT, TRAP, _build_tables, _event_values,  # noqa: F401
                                 _in_region, _step_fn, _transitions, classify, discounting)
from mbb_suite.vi.cli import _default_out, _grid_arg, add_vi_parser, run_vi  # noqa: F401
from mbb_suite.vi.grid import Grid  # noqa: F401
from mbb_suite.vi.policy import greedy_policy  # noqa: F401
from mbb_suite.vi.settings import (DEFAULT_GAMMA, INTEGRATORS, MODES, VISettings, _boolean_list, _choice,  # noqa: F401
                                   _int_list, read_settings)
from mbb_suite.vi.solver import (BOLTZMANN_SCALE, _mode_code, _residual, _sweep_blocks,  # noqa: F401
                                 bellman_residual, solve)

__all__ = [
    "EVENTS", "Grid", "VISettings", "VIResult", "read_settings", "classify", "solve", "bellman_residual",
    "save", "load", "greedy_policy", "add_vi_parser", "run_vi", "DEFAULT_GAMMA",
    "npz_sha256", "read_npz", "read_npz_artifact", "save_npz", "verify_checksum", "CHECKSUM_KEY",
    "discounting", "check_discount",
]
