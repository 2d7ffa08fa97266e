"""``cell_overhead``: a whole car training cell (``runner.train`` with its default evaluations,
checkpoints, CSV rows and ghost V^pi) against bare PPO of the same steps, for the baseline and vi-fixed
arms at lambda 0.95, with the extra seconds broken down by component.

Times whole runs: ``--cell-repeats`` interleaved (bare, cell) pairs of ``--cell-steps`` steps each,
median ratio; ``--cell-set KEY=VALUE`` changes a cell setting, e.g. ``replay_every=50`` for Rerun
recordings or ``ghost_critic=false``."""

from __future__ import annotations

import dataclasses
import os
import statistics
import time
from typing import Any

from .common import Options, _fmt_rate, _table, benchmark, busy_warning


CELL_TARGET_RATIO = 1.2       # a training cell's wall time <= 1.2 x bare PPO's for the same steps
CELL_VARIANTS = (("baseline", 0.95), ("vi-fixed", 0.95))
CELL_PROJECTED_STEPS = 300_000   # the paper's budget, for the projected minutes and per-cell seconds


class _Timers:
    """Wall and CPU seconds and call counts of patched functions; :meth:`wrap` patches, :meth:`restore`
    undoes. A wrapper costs about a microsecond (``perf_counter`` + ``process_time``), so the benchmark
    times the runs with the wrappers on (bare and cell alike)."""

    _ABSENT = object()

    def __init__(self):
        self.seconds: dict[str, float] = {}
        self.cpu: dict[str, float] = {}
        self.calls: dict[str, int] = {}
        self.eval_steps = 0
        self._undo: list[tuple[Any, str, Any]] = []

    def reset(self) -> None:
        self.seconds, self.cpu, self.calls, self.eval_steps = {}, {}, {}, 0

    def _add(self, key: str, seconds: float, cpu: float) -> None:
        self.seconds[key] = self.seconds.get(key, 0.0) + seconds
        self.cpu[key] = self.cpu.get(key, 0.0) + cpu
        self.calls[key] = self.calls.get(key, 0) + 1

    def wrap(self, owner, attr: str, key: str, count_predicts: bool = False) -> None:
        fn = getattr(owner, attr)
        timers = self

        def wrapper(*args, **kwargs):
            model = args[0] if count_predicts else None
            if model is not None:   # evaluate(model, ...): count its env steps (one predict per step)
                predict = model.predict

                def counted(*a, **k):
                    timers.eval_steps += 1
                    return predict(*a, **k)
                model.predict = counted
            c0, t0 = time.process_time(), time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                timers._add(key, time.perf_counter() - t0, time.process_time() - c0)
                if model is not None:
                    del model.predict

        self._undo.append((owner, attr, owner.__dict__.get(attr, self._ABSENT)))
        setattr(owner, attr, wrapper)

    def restore(self) -> None:
        for owner, attr, original in reversed(self._undo):
            if original is self._ABSENT:
                delattr(owner, attr)
            else:
                setattr(owner, attr, original)
        self._undo.clear()


def _cell_timers():
    from mbb_suite.experiments import runner
    from mbb_suite.rl.ppo import MBBPPO

    timers = _Timers()
    timers.wrap(MBBPPO, "learn", "learn")
    timers.wrap(MBBPPO, "collect_rollouts", "collect")        # includes the callback: rows, evals, checkpoints
    timers.wrap(MBBPPO, "train", "train")                     # includes the ghost fit
    timers.wrap(MBBPPO, "_train_ghost", "ghost")
    timers.wrap(runner, "evaluate", "evaluate", count_predicts=True)
    timers.wrap(runner._Progress, "_on_step", "on_step")     # every env step; includes rows
    timers.wrap(runner._Progress, "_write_row", "rows")      # includes evaluate
    timers.wrap(runner, "save_checkpoint", "checkpoint")
    timers.wrap(runner, "save_model", "save_model")
    timers.wrap(runner._Progress, "_record", "record")
    return timers


def _cell_run(cfg, bare: bool, timers: _Timers) -> dict[str, Any]:
    """One timed run: bare PPO (``build_model`` + ``learn``, no callback, no ghost) or the whole cell
    (``runner.train`` into ``cfg.out``)."""
    from mbb_suite.experiments import runner

    timers.reset()
    c0, t0 = time.process_time(), time.perf_counter()
    if bare:
        spec = runner.resolve(dataclasses.replace(cfg, ghost_critic=False))
        env = runner.make_env(spec)
        model = runner.build_model(spec, env)
        model.set_logger(runner._quiet_logger())     # as the cell (SB3's default makes a $TMPDIR folder)
        model.learn(total_timesteps=cfg.timesteps)
        steps = model.num_timesteps
        env.close()
    else:
        run_dir = runner.train(cfg, progress="none")
        steps = int((run_dir / "DONE").read_text())
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {"wall_s": wall, "cpu_s": cpu, "steps": steps, "steps_per_s": steps / wall,
            "steps_per_cpu_s": steps / cpu, "cpu_share": cpu / wall, "seconds": dict(timers.seconds),
            "cpu": dict(timers.cpu), "calls": dict(timers.calls), "eval_steps": timers.eval_steps}


def _cell_components(bare: dict, cell: dict, clock: str = "cpu") -> dict[str, dict[str, float]]:
    """The cell's extra seconds (``clock`` "cpu": CPU seconds of this process, "seconds": wall), by
    component (exclusive times), against the bare run."""
    total = "cpu_s" if clock == "cpu" else "wall_s"
    s, c = cell[clock], cell["calls"]
    get = lambda d, k: d.get(k, 0.0)   # noqa: E731
    parts = {
        "evaluate": (get(s, "evaluate"), c.get("evaluate", 0)),
        "ghost critic fit": (get(s, "ghost"), c.get("ghost", 0)),
        "checkpoint saves": (get(s, "checkpoint"), c.get("checkpoint", 0)),
        "CSV rows (excl. evaluate)": (get(s, "rows") - get(s, "evaluate"), c.get("rows", 0)),
        "per-step callback (excl. rows)": (get(s, "on_step") - get(s, "rows"), c.get("on_step", 0)),
        "recordings (Rerun)": (get(s, "record"), c.get("record", 0)),
        "final model.zip": (get(s, "save_model"), c.get("save_model", 0)),
        # train() before/after learn (lock, config.json with the V^M sha256, DONE) vs build_model + env
        "setup/teardown (excl. model.zip)": ((cell[total] - get(s, "learn") - get(s, "save_model"))
                                             - (bare[total] - get(bare[clock], "learn")), 1),
    }
    named = sum(v for v, _ in parts.values())
    parts["rest (PPO itself: noise)"] = (cell[total] - bare[total] - named, 0)
    return {k: {"seconds": v, "calls": n, "ms_per_call": 1e3 * v / n if n else None,
                "of_bare": v / bare[total]} for k, (v, n) in parts.items()}


def _projected_calls(component: str, cfg, n_steps: int, total: int) -> int | None:
    """How often a 300K cell (``total`` steps) with ``cfg``'s schedule calls a component (None: its
    cost scales with the steps)."""
    iterations = -(-total // n_steps)       # SB3 runs whole iterations: 293 for 300K
    steps = iterations * n_steps
    if component == "evaluate":
        return steps // cfg.eval_every
    if component == "checkpoint saves":
        return (steps - 1) // cfg.checkpoint_every    # the last one is replaced by model.zip (after learn)
    if component == "ghost critic fit":     # PPO MBB arms only
        return iterations if cfg.variant != "baseline" and cfg.wants_ghost else 0
    if component == "CSV rows (excl. evaluate)":
        return iterations
    if component == "recordings (Rerun)":   # iterations 0, N, 2N, ... and one of the trained policy
        return (len(range(0, iterations, cfg.replay_every)) + (iterations % cfg.replay_every != 0)
                if cfg.replay_every else 0)
    if component in ("final model.zip", "setup/teardown (excl. model.zip)"):
        return 1
    return None                              # the rest scales with the steps


CELL_FIXED_FIELDS = ("task", "task_set", "algo", "variant", "lam", "seed", "timesteps", "out")


def _cell_settings(texts) -> dict[str, Any]:
    """``["ghost_critic=false", "eval_every=20480"]`` -> RunConfig fields (TOML values; a bare word is a
    string); ValueError for a malformed item, an unknown field or one the benchmark fixes itself."""
    import tomllib

    from mbb_suite.experiments.runner import RunConfig

    fields = {f.name for f in dataclasses.fields(RunConfig)} - set(CELL_FIXED_FIELDS)
    out = {}
    for text in texts:
        key, sep, raw = (part.strip() for part in text.partition("="))
        if not sep or key not in fields:
            raise ValueError(f"--cell-set {text!r}: expected KEY=VALUE with KEY one of {', '.join(sorted(fields))}")
        try:
            value = tomllib.loads(f"v = {raw}")["v"]
        except tomllib.TOMLDecodeError:
            value = raw
        out[key] = tuple(value) if isinstance(value, list) else value
    return out


@benchmark("cell_overhead", "car PPO cell (runner.train: rows, evaluations, checkpoints, ghost V^pi) vs bare PPO")
def _bench_cell_overhead(opts: Options) -> dict:
    """Steps/s of ``runner.train`` (a cell at its default settings) against bare PPO
    (``build_model`` + ``learn``, no callback, no ghost critic) for the car's baseline and vi-fixed
    arms, with a breakdown of the difference."""
    import tempfile

    import torch

    from mbb_suite.experiments import runner

    n = opts.cell_steps
    settings = _cell_settings(opts.cell_set)
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                 # as runner.train
    timers = _cell_timers()
    tmp = tempfile.TemporaryDirectory(prefix="mbb-bench-cell-")
    try:
        def cfg(variant: str, lam: float, out: str, **kw):
            return runner.RunConfig(task="car", variant=variant, lam=lam, seed=opts.seed, timesteps=n, out=out,
                                    **{**settings, **kw})

        # warm-up (imports, first MuJoCo compile, V^M load, first evaluate/save) outside the timings
        t0 = time.perf_counter()
        n_steps = int(runner.resolve(runner.RunConfig(task="car")).hyperparameters["n_steps"])
        for variant, lam in CELL_VARIANTS:
            warm = runner.RunConfig(task="car", variant=variant, lam=lam, seed=opts.seed, timesteps=n_steps,
                                    out=os.path.join(tmp.name, "warmup"), eval_every=n_steps, eval_episodes=1,
                                    checkpoint_every=n_steps)
            _cell_run(warm, bare=False, timers=timers)
        warmup = time.perf_counter() - t0

        runs: dict[str, list[tuple[dict, dict]]] = {v: [] for v, _ in CELL_VARIANTS}
        for r in range(opts.cell_repeats):       # interleaved: bare, cell, bare, cell, ...
            for variant, lam in CELL_VARIANTS:
                bare = _cell_run(cfg(variant, lam, os.path.join(tmp.name, "bare")), bare=True, timers=timers)
                cell = _cell_run(cfg(variant, lam, os.path.join(tmp.name, f"cell{r}")), bare=False, timers=timers)
                runs[variant].append((bare, cell))
                print(f"  {variant} repeat {r + 1}/{opts.cell_repeats}: bare {bare['steps_per_s']:.0f} steps/s, "
                      f"cell {cell['steps_per_s']:.0f} steps/s, ratio wall {cell['wall_s'] / bare['wall_s']:.2f} "
                      f"CPU {cell['cpu_s'] / bare['cpu_s']:.2f}", flush=True)
        configs = {variant: cfg(variant, lam, tmp.name) for variant, lam in CELL_VARIANTS}
        defaults = configs["baseline"]
    finally:
        timers.restore()
        tmp.cleanup()
        torch.set_num_threads(threads)

    result: dict[str, Any] = {
        "task": "car", "steps": n, "repeats": opts.cell_repeats, "warmup_seconds": warmup,
        "target_cell_over_bare": CELL_TARGET_RATIO, "torch_threads": 1, "cell_set": settings,
        "cell_settings": {"eval_every": defaults.eval_every, "eval_episodes": defaults.eval_episodes,
                          "checkpoint_every": defaults.checkpoint_every, "replay_every": defaults.replay_every,
                          "replay_episodes": defaults.replay_episodes, "ghost_critic": defaults.wants_ghost},
        "variants": {}}
    rows, parts_rows = [], []
    for (variant, lam), pairs in zip(CELL_VARIANTS, runs.values()):
        ratios = [c["wall_s"] / b["wall_s"] for b, c in pairs]
        cpu_ratios = [c["cpu_s"] / b["cpu_s"] for b, c in pairs]
        mid = sorted(range(len(pairs)), key=lambda i: cpu_ratios[i])[(len(pairs) - 1) // 2]   # the median pair
        bare, cell = pairs[mid]
        comps = _cell_components(bare, cell, "cpu")
        bare_rate = statistics.median(b["steps_per_s"] for b, _ in pairs)
        cell_rate = statistics.median(c["steps_per_s"] for _, c in pairs)
        ratio, cpu_ratio = statistics.median(ratios), statistics.median(cpu_ratios)
        # 1 + the named components' extra CPU seconds / bare's, per pair: leaves out the run-to-run noise
        # of PPO's own work (the policies take identical steps in both runs; only their timing differs)
        estimates = [1.0 + sum(c["of_bare"] for k, c in _cell_components(b, c_, "cpu").items()
                               if not k.startswith("rest")) for b, c_ in pairs]
        estimate = statistics.median(estimates)
        shares = [x["cpu_share"] for pair in pairs for x in pair]
        v = {"lam": lam, "bare_steps_per_s": bare_rate, "cell_steps_per_s": cell_rate, "ratio": ratio,
             "ratios": ratios, "pass": ratio <= CELL_TARGET_RATIO,
             "cpu_ratio": cpu_ratio, "cpu_ratios": cpu_ratios, "cpu_pass": cpu_ratio <= CELL_TARGET_RATIO,
             "component_ratio": estimate, "component_ratios": estimates,
             "component_pass": estimate <= CELL_TARGET_RATIO,
             "bare_steps_per_cpu_s": statistics.median(b["steps_per_cpu_s"] for b, _ in pairs),
             "cell_steps_per_cpu_s": statistics.median(c["steps_per_cpu_s"] for _, c in pairs),
             "bare_steps_per_s_all": [b["steps_per_s"] for b, _ in pairs],
             "cell_steps_per_s_all": [c["steps_per_s"] for _, c in pairs],
             "cpu_share_best": max(shares), "cpu_share_all": shares,
             "projected_minutes_bare": CELL_PROJECTED_STEPS / bare_rate / 60,
             "projected_minutes_cell": CELL_PROJECTED_STEPS / cell_rate / 60,
             "median_pair": {"bare": bare, "cell": cell}, "components": comps,
             "eval_steps_per_evaluate": (cell["eval_steps"] / cell["calls"]["evaluate"]
                                         if cell["calls"].get("evaluate") else None)}
        projected_extra = 0.0                  # the 300K cell's extra CPU seconds
        for name, comp in comps.items():
            k = _projected_calls(name, configs[variant], n_steps, CELL_PROJECTED_STEPS)
            comp["projected_300k_calls"] = k
            if k is None:                      # scales with the steps
                comp["projected_300k_seconds"] = comp["seconds"] * CELL_PROJECTED_STEPS / n
            elif comp["calls"]:
                comp["projected_300k_seconds"] = comp["seconds"] / comp["calls"] * k
            else:                              # not called in this run: 0 if a 300K cell doesn't either
                comp["projected_300k_seconds"] = 0.0 if k == 0 else None
            projected_extra += comp["projected_300k_seconds"] or 0.0
            per = f"{comp['ms_per_call']:.1f}" if comp["ms_per_call"] is not None else "-"
            proj = ("n/a" if comp["projected_300k_seconds"] is None else f"{comp['projected_300k_seconds']:.0f} s")
            proj += f" ({k})" if k is not None else ""
            parts_rows.append([variant, name, f"{comp['seconds']:.2f}", str(comp["calls"]) if comp["calls"] else "-",
                               per, f"{comp['of_bare']:+.3f}", proj])
        bare_300k = bare["cpu_s"] * CELL_PROJECTED_STEPS / n
        unknown = any(c["projected_300k_seconds"] is None for c in comps.values())   # not called at this N
        v["projected_300k_cpu_ratio"] = None if unknown else (bare_300k + projected_extra) / bare_300k
        parts_rows.append([variant, "= cell/bare (CPU)", f"{cell['cpu_s'] - bare['cpu_s']:.2f}", "", "",
                           f"{cell['cpu_s'] / bare['cpu_s']:.3f}",
                           "n/a" if unknown else f"{v['projected_300k_cpu_ratio']:.3f} (300K)"])
        result["variants"][variant] = v
        rows.append([f"{variant} (lam {lam:g})", _fmt_rate(bare_rate), _fmt_rate(cell_rate),
                     f"{ratio:.2f} {'PASS' if v['pass'] else 'MISS'}", " ".join(f"{r:.2f}" for r in ratios),
                     f"{cpu_ratio:.2f} {'PASS' if v['cpu_pass'] else 'MISS'}",
                     " ".join(f"{r:.2f}" for r in cpu_ratios),
                     f"{estimate:.2f} {'PASS' if v['component_pass'] else 'MISS'}",
                     f"{v['projected_minutes_bare']:.1f} / {v['projected_minutes_cell']:.1f}",
                     f"{min(shares):.0%}-{max(shares):.0%}"])
    s = result["cell_settings"]
    print(f"car PPO cell vs bare PPO, {n} steps, {opts.cell_repeats} interleaved repeat(s) (bare, cell, ...), "
          f"torch 1 thread; cell {'settings (--cell-set ' + str(settings) + ')' if settings else 'defaults'}: eval {s['eval_episodes']} episodes every {s['eval_every']} steps, "
          f"checkpoint every {s['checkpoint_every']}, ghost V^pi {s['ghost_critic']} (MBB arms), "
          f"replay_every {s['replay_every']}")
    print(_table(["variant", "bare steps/s", "cell steps/s", f"wall cell/bare<={CELL_TARGET_RATIO}", "all",
                  f"CPU cell/bare<={CELL_TARGET_RATIO}", "all", "components", "300K min bare/cell", "cpu share"],
                 rows))
    print("bare = runner.build_model (ghost_critic=False) + model.learn, no callback; cell = runner.train "
          "(progress='none') into a temp dir; steps/s and ratios are medians over the repeats; CPU = this "
          "process's CPU seconds (one thread: equal to wall on an idle core, less sensitive to other load); "
          "components = 1 + the named components' extra CPU seconds / bare's (the breakdown without its 'rest')")
    print(f"\nbreakdown of the median repeat's extra CPU seconds (cell - bare; of_bare = contribution to the CPU "
          f"ratio; 300K = per-call cost x calls of a {CELL_PROJECTED_STEPS // 1000}K cell, or scaled by steps):")
    print(_table(["variant", "component", "seconds", "calls", "ms/call", "of_bare", "300K"], parts_rows))
    for variant, v in result["variants"].items():
        if v["eval_steps_per_evaluate"] is not None:
            print(f"{variant}: {v['eval_steps_per_evaluate']:.0f} env steps per evaluate "
                  f"({s['eval_episodes']} deterministic episodes, at most {s['eval_episodes']} x max_steps)")
    warning = busy_warning(result["variants"])
    result["busy_warning"] = warning
    if warning:
        print(warning)
    return result
