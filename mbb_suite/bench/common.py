"""Shared pieces of the benchmarks: the registry, :class:`Options`, :func:`measure`'s timing and the
report helpers (tables, verdicts, the busy-machine warning).

Timing discipline (shared by every step-loop benchmark through :func:`measure`): ``time.perf_counter``,
a warm-up that also calibrates the number of steps, then ``--repeats`` timed runs of about
``--seconds`` each, interleaved across the loops of one benchmark so that slow drifts of the machine
hit every loop alike; the best run is the headline number (the median is kept in the JSON).
"""

from __future__ import annotations

import statistics
import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np

__all__ = ["Options", "Loop", "BENCHMARKS", "benchmark", "measure", "busy_warning"]


# --- registry -------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Options:
    seconds: float = 1.5      # length of one timed repeat of one loop
    repeats: int = 3
    warmup: float = 0.3       # seconds of warm-up (and step-count calibration) per loop
    seed: int = 0
    vi_quick: bool = False    # vi: only the car default grid
    vi_no_quadrotor: bool = False   # vi: skip the quadrotor 6-D solve
    ppo_iters: int = 3        # ppo: PPO iterations (n_steps each) per timed repeat
    cell_steps: int = 20480   # cell_overhead: env steps of each bare / cell run
    cell_repeats: int = 1     # cell_overhead: interleaved (bare, cell) pairs per variant
    cell_set: tuple[str, ...] = ()   # cell_overhead: RunConfig fields of the cell, "KEY=VALUE" (TOML values)


@dataclass(frozen=True)
class _Entry:
    fn: Callable[[Options], dict]
    help: str


BENCHMARKS: dict[str, _Entry] = {}


def benchmark(name: str, help: str = ""):
    """Register ``fn(opts) -> dict`` as benchmark ``name`` (selectable with ``--only name``)."""
    def register(fn: Callable[[Options], dict]):
        if name in BENCHMARKS:
            raise ValueError(f"benchmark {name!r} registered twice")
        BENCHMARKS[name] = _Entry(fn, help or (fn.__doc__ or "").strip().splitlines()[0])
        return fn
    return register


# --- timing ---------------------------------------------------------------------------------------

@dataclass
class Loop:
    """A timed loop: ``run(inputs)`` performs ``len(inputs)`` steps and returns how many resets it did.

    ``inputs(n)`` pre-generates the per-step inputs (random actions) outside the timed region.
    """

    name: str
    run: Callable[[np.ndarray], int]
    inputs: Callable[[int], np.ndarray]


def measure(loops: list[Loop], opts: Options) -> dict[str, dict[str, Any]]:
    """Steps/s of each loop: warm-up + calibration, then ``opts.repeats`` interleaved timed runs."""
    plans = {}
    for loop in loops:
        chunk, steps, t0 = loop.inputs(64), 0, time.perf_counter()
        while True:
            loop.run(chunk)
            steps += len(chunk)
            elapsed = time.perf_counter() - t0
            if elapsed >= opts.warmup:
                break
        n = max(200, int(steps / elapsed * opts.seconds))
        plans[loop.name] = (loop, loop.inputs(n))
    runs: dict[str, list[tuple[float, int, float]]] = {name: [] for name in plans}
    for _ in range(opts.repeats):
        for name, (loop, inputs) in plans.items():
            c0, t0 = time.process_time(), time.perf_counter()
            resets = loop.run(inputs)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            runs[name].append((len(inputs) / wall, resets, cpu / wall))
    out = {}
    for name, rs in runs.items():
        rates = [r for r, _, _ in rs]
        n = len(plans[name][1])
        best = max(range(len(rs)), key=lambda i: rates[i])
        out[name] = {"best": rates[best], "median": statistics.median(rates), "all": rates, "steps": n,
                     "resets_per_1k": 1000.0 * statistics.mean(k for _, k, _ in rs) / n,
                     # CPU time / wall time of the best run: well below 1 means the machine was busy
                     "cpu_share_best": rs[best][2], "cpu_share_all": [c for _, _, c in rs]}
    return out


def busy_warning(rates: dict[str, dict[str, Any]], threshold: float = 0.95) -> str | None:
    """A warning naming the loops whose best run got less than ``threshold`` of a CPU (others ran too)."""
    busy = {k: v["cpu_share_best"] for k, v in rates.items() if v["cpu_share_best"] < threshold}
    if not busy:
        return None
    return ("warning: the machine was busy, these loops got less than a full CPU in their best run "
            "(rates are low and ratios noisy): " + ", ".join(f"{k} {v:.0%}" for k, v in busy.items()))


def _fmt_rate(x: float | None) -> str:
    return "n/a" if x is None else f"{x:,.0f}"


def _verdict(value: float | None, target: float) -> str:
    if value is None:
        return "n/a"
    return f"{value:.2f} {'PASS' if value >= target else 'MISS'}"


def _table(header: list[str], rows: list[list[str]]) -> str:
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    line = lambda cells: "  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths)))
    return "\n".join([line(header), line(["-" * w for w in widths]), *map(line, rows)])


def _report_notes(result: dict, rates: dict, cheetah_note: str) -> None:
    """Print the HalfCheetah note and the busy-machine warning; keep the warning in ``result``."""
    if cheetah_note:
        print(f"note: {cheetah_note}")
    result["busy_warning"] = busy_warning(rates)
    if result["busy_warning"]:
        print(result["busy_warning"])
