"""Benchmarks of the suite: ``python -m mbb_suite.bench [--only NAME ...] [--json PATH]``.

A registry of named benchmarks. Each is a function ``fn(opts) -> dict`` registered with
:func:`benchmark`; it prints a small table and returns a dict of plain numbers (and strings), which
``--json PATH`` writes together with the machine and library versions. Benchmarks *report*: a
missed target prints ``MISS`` but never fails the process (the exit status is non-zero only when a
benchmark itself crashes or an unknown name is asked for).

One module per benchmark, registered in this order when the package is imported:

* :mod:`.env` ``env``: env steps/s of the six tasks against the physics-only cost of the same model;
  HalfCheetah-v5 (:mod:`.cheetah`) as a reference number.
* :mod:`.car_physics_step` ``car-physics-step``: the v1 and v0 cars at other MuJoCo steps, speed and
  drift from the finest step.
* :mod:`.vi` ``vi``: value-iteration solve times (``--vi-quick`` only the car default grid,
  ``--vi-no-quadrotor`` skips the 6-D solve).
* :mod:`.ppo` ``ppo``: seconds per 1K car env steps of MBB-PPO vs plain SB3 PPO vs our baseline arm,
  one torch thread (``--ppo-iters`` iterations per repeat).
* :mod:`.cell_overhead` ``cell_overhead``: a whole car training cell (``runner.train`` with its default
  evaluations, checkpoints, CSV rows and ghost V^pi) against bare PPO of the same steps, baseline and
  vi-fixed at lambda 0.95, with the extra seconds broken down by component (``--cell-steps`` steps per
  run, ``--cell-repeats`` interleaved bare/cell pairs, ``--cell-set KEY=VALUE`` changes a cell setting,
  e.g. ``replay_every=50`` for Rerun recordings or ``ghost_critic=false``).
* :mod:`.engine` ``engine``: per-learner PPO throughput of the seed-batched engine (N = 10) against SB3
  MBB-PPO on the car, whole iterations, interleaved repetitions (``ppo_throughput_ratio``, target >= 6).

``vi`` and ``ppo`` time whole solves / PPO iterations (interleaved repeats, best-of) and
``cell_overhead`` whole runs (interleaved pairs, median ratio) instead of :func:`measure`'s step loops.

Timing discipline (shared by every benchmark through :mod:`.common`'s :func:`measure`):
``time.perf_counter``, a warm-up that also calibrates the number of steps, then ``--repeats`` timed
runs of about ``--seconds`` each, interleaved across the loops of one benchmark so that slow drifts of
the machine hit every loop alike; the best run is the headline number (the median is kept in the
JSON). Everything runs in this one thread (MuJoCo's ``mj_step`` is single-threaded); other load on the
machine shows up as noise, so compare numbers of one run, not across machines. The command line is
:mod:`.cli` (``python -m mbb_suite.bench`` runs its :func:`main`).

Adding a benchmark: a new module here, imported below (the import order is the run order)::

    from .common import Options, benchmark

    @benchmark("name", "one line of what it measures")
    def _bench_name(opts: Options) -> dict:
        ...
        return {"some_rate": 123.0}
"""

from __future__ import annotations

from .common import (BENCHMARKS, Loop, Options, _Entry, _fmt_rate, _report_notes, _table, _verdict,
                     benchmark, busy_warning, measure)

# the benchmarks, in their registry (and run) order
from .env import ENV_TARGET_PHYSICS_RATIO, _bench_env, _env_loop, _physics_loop  # isort: skip
from .cheetah import _cheetah_physics_loop, _make_half_cheetah, _MissingModule  # isort: skip
from .car_physics_step import (CAR_PHYSICS_STEPS, _bench_car_physics_step, _car_open_loop,  # isort: skip
                               _car_with_physics_step)
from .vi import VI_STRETCH, VI_TARGETS, _bench_vi, _vi_case  # isort: skip
from .ppo import PPO_TARGET_RATIO, _bench_ppo, _timed_ppo  # isort: skip
from .cell_overhead import (CELL_FIXED_FIELDS, CELL_PROJECTED_STEPS, CELL_TARGET_RATIO,  # isort: skip
                            CELL_VARIANTS, _bench_cell_overhead, _cell_components, _cell_run,
                            _cell_settings, _cell_timers, _projected_calls, _Timers)
from .engine import ENGINE_TARGET_RATIO, _bench_engine  # isort: skip
from .cli import _machine, main, run  # isort: skip

__all__ = ["Options", "Loop", "BENCHMARKS", "benchmark", "measure", "busy_warning", "run", "main"]
