"""One policy across several arenas of a family, in one Rerun ``.rrd`` (issue 26 item 5, docs/design.md D12):
``mbb-suite replay --family car_arenas --split test --arenas 4 --policy vi-greedy --out runs/arenas.rrd``.

* **Arenas**: episode k plays the k-th accepted arena of the split (``--arenas N``: the first N,
  :class:`mbb_suite.vi.arenas.Catalogue`) or the k-th of ``--arena-ids`` (each an accepted id of that
  split), from the start drawn with ``env.reset(seed=seed + k, options={"arena": id})``.
* **Policies** (:func:`arena_policies`): ``random`` (seeded ``seed + k`` for episode k), ``vi-greedy``
  (the greedy policy on the arena's own V^M, :func:`mbb_suite.vi.arenas.solve_arena`: solved once and
  cached per arena as the family code does), ``mpc`` (the expert on the arena's task), a ``model.zip``
  or a run folder (loaded once, deterministic).
* **A trained arena cell** (``mbb-suite arenas-experiment``, a seed folder whose ``config.json`` has
  ``arenas``): :func:`replay_arena_run` replays its ``model.zip`` across test arenas of its family
  (``mbb-suite replay --run RUN --arenas N``).
* **The recording** has the layout of :mod:`mbb_suite.viz.rerun`, except that the arena is not static:
  each episode's arena (walls, *its* boxes as ``arena/obstacles``, floor, start, goal) is logged at the
  episode's first tick ``G_k`` of the ``step`` timeline, replacing the previous episode's, so the scene
  at any tick shows the arena that episode was played in (never the base task's boxes). Every frame
  but the terminal one also carries ``values/vm`` (the arena's V^M grid along the path) and, for a
  model with a critic, ``values/vpi``; the ``events`` log names the arena of each episode.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from mbb_suite.experiments.episodes import EpisodeRecord, run_episode
from mbb_suite.io.checks import UserError
from mbb_suite.task import TaskError, families

DEFAULT_ARENAS = 3
__all__ = ["DEFAULT_ARENAS", "arena_ids", "arena_policies", "is_arena_run", "record_arena_episodes",
           "replay_arena_run", "run_arena_replay", "write_arena_recording"]


def _family(family, flag: str = "--family") -> families.Family:
    try:
        return families.load_family(family)
    except (TaskError, FileNotFoundError, OSError) as exc:
        raise UserError(f"{flag}: {exc}") from None


def arena_ids(family, split: str = "test", n: int | None = None, ids: Sequence[int] | None = None) -> list[int]:
    """The arenas to replay: ``ids`` (each checked: an id of ``split``, accepted) or the first ``n``
    accepted arenas of ``split`` (default :data:`DEFAULT_ARENAS`). :class:`UserError` names the flag."""
    from mbb_suite.vi.arenas import Catalogue, verdict

    fam = _family(family)
    if split not in families.SPLITS:
        raise UserError(f"--split must be one of {list(families.SPLITS)}, got {split!r}")
    if ids is None:
        n = DEFAULT_ARENAS if n is None else n
        if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
            raise UserError(f"--arenas must be a positive integer, got {n!r}")
        try:
            return Catalogue(fam, split).ids(int(n))
        except ValueError as exc:
            raise UserError(f"--arenas: {exc}") from None
    if not len(ids):
        raise UserError("--arena-ids: give at least one id")
    first, end = families.SPLITS[split]
    for i in ids:
        if not first <= i < end:
            raise UserError(f"--arena-ids: {i} is not an id of the {split!r} split ({first} .. {end - 1}); "
                            f"pick ids of that split or change --split")
        v = verdict(fam, i)
        if not v.accepted:
            raise UserError(f"--arena-ids: arena {i} of {fam.name!r} was rejected ({v.reason}); "
                            f"`mbb-suite arenas --family {fam.name} --split {split}` lists accepted ids")
    return [int(i) for i in ids]


class _Pinned:
    """An arena env whose ``reset`` always plays one arena, with that arena's ``task`` before the first
    reset too (what :func:`run_episode` and the policy factories read); everything else is the env's."""

    def __init__(self, env, arena: int):
        self._env, self.arena, self.task = env, int(arena), env.catalogue.task(int(arena))

    def reset(self, *, seed=None, options=None):
        return self._env.reset(seed=seed, options={**(options or {}), "arena": self.arena})

    def __getattr__(self, name):
        return getattr(self._env, name)


class _Recorder:
    """A model's deterministic policy that keeps the observations it acted on (for ``values/vpi``)."""

    def __init__(self, model):
        self.model, self.obs = model, []

    def reset(self):
        self.obs = []

    def __call__(self, obs):
        self.obs.append(np.array(obs, dtype=np.float32))
        return self.model.predict(obs, deterministic=True)[0]


def arena_policies(spec, seed: int = 0) -> Callable[[Any, int], Any]:
    """``spec`` (``--policy``) as a factory ``(pinned_env, k) -> policy`` for episode k (module doc)."""
    from mbb_suite.experiments.policies import FACTORIES, ModelPolicy, make_policy

    if callable(spec):
        return lambda env, k: spec
    if spec == "vi-greedy":
        from mbb_suite.vi.arenas import solve_arena
        from mbb_suite.vi.policy import greedy_policy

        return lambda env, k: greedy_policy(solve_arena(env.task), env.task)
    if spec in FACTORIES:
        return lambda env, k: make_policy(spec, env, seed + k)
    if isinstance(spec, (str, os.PathLike)) and Path(spec).exists():
        try:
            model = ModelPolicy(spec).model
        except (FileNotFoundError, ValueError) as exc:
            raise UserError(f"--policy: {exc}") from None
        return lambda env, k: _Recorder(model)
    raise UserError(f"--policy: unknown policy {spec!r}: expected one of {sorted(FACTORIES)}, a model.zip or a run "
                    f"folder")


def _series(task, policy, ep: EpisodeRecord) -> dict[str, np.ndarray]:
    """``values/vm`` (the arena's grid V^M at each state) and, for a model with a critic, ``values/vpi``;
    no value at the terminal frame (NaN, not drawn)."""
    from mbb_suite.vi.arenas import solve_arena

    out = {"values/vm": np.append(solve_arena(task).value(ep.states[:-1]), np.nan)}
    v_pi = getattr(getattr(policy, "model", None), "v_pi", None)
    if isinstance(policy, _Recorder) and v_pi is not None and policy.obs:
        import torch

        with torch.no_grad():
            values = v_pi(torch.as_tensor(np.stack(policy.obs)))
        if values is not None:
            out["values/vpi"] = np.append(values.numpy().ravel()[: ep.steps], np.nan)
    return out


def write_arena_recording(env, episodes: Sequence[tuple[Any, EpisodeRecord]], out: "str | os.PathLike",
                          name: str) -> Path:
    """Write ``(task, episode)`` pairs (each episode played in the arena of its task) to ``out`` (layout:
    module doc); ``env`` is an arena env of the family, for the robot's geoms."""
    from mbb_suite.viz.rerun import _check_predicted, _log_arena, _log_episode, _log_robot_body, recording

    with recording(out, sorted({s for _, ep in episodes for s in (ep.scalars or {})}), name) as rec:
        _log_robot_body(rec, env)
        offset = 0
        for task, ep in episodes:
            _log_arena(rec, task, tick=offset)
            _log_episode(rec, task, ep, offset, _check_predicted(task, ep.plans, ep), where=f" in {task.name}")
            offset += ep.steps + 1
    return Path(out)


def record_arena_episodes(family, policy, out: "str | os.PathLike", split: str = "test", n: int | None = None,
                          ids: Sequence[int] | None = None, seed: int = 0, name: str | None = None) -> dict[str, Any]:
    """One episode of ``policy`` in each arena (:func:`arena_ids`) into the ``.rrd`` ``out``. Returns
    ``path``, ``family``, ``split``, ``arenas``, ``boxes`` (per arena), ``seeds``, ``steps``, ``events``,
    ``returns`` and ``series``."""
    from mbb_suite.vi.arenas import arena_env

    fam = _family(family)
    make = arena_policies(policy, seed)
    arenas = arena_ids(fam, split, n, ids)
    env = arena_env(fam, split, n_arenas=1)
    try:
        played = []
        for k, i in enumerate(arenas):
            pinned = _Pinned(env, i)
            pol = make(pinned, k)
            ep = run_episode(pinned, pol, seed=seed + k, index=k)
            ep.scalars = _series(pinned.task, pol, ep)
            played.append((pinned.task, ep))
        env.reset(options={"arena": arenas[0]})   # the robot's geoms at a reset pose
        label = policy if isinstance(policy, str) else getattr(policy, "__name__", "policy")
        path = write_arena_recording(env, played, out, name or f"{fam.name} ({split}): {label} on {len(arenas)} "
                                                                f"arena(s)")
    finally:
        env.close()
    eps = [ep for _, ep in played]
    return {"path": str(path), "family": fam.name, "split": split, "arenas": arenas,
            "boxes": [len(task.obstacles) for task, _ in played], "seeds": [ep.seed for ep in eps],
            "steps": [ep.steps for ep in eps], "events": [ep.outcome for ep in eps],
            "returns": [ep.total_reward for ep in eps], "series": sorted(eps[0].scalars) if eps else []}


def _run_config(run_dir: Path) -> "dict | None":
    try:
        return json.loads((run_dir / "config.json").read_text())
    except (OSError, ValueError):
        return None


def is_arena_run(run_dir) -> bool:
    """Is ``run_dir`` a trained arena family's cell (its ``config.json`` names the family)?"""
    config = _run_config(Path(run_dir))
    return bool(config and config.get("arenas"))


def run_family(run_dir: "str | Path") -> families.Family:
    """The family an arena cell trained on: its recorded ``family_file`` if it is still the recorded
    family (hash), else the shipped family of that name if that is; otherwise :class:`UserError`."""
    config = _run_config(Path(run_dir)) or {}
    record = config.get("arenas") or {}
    for candidate in (record.get("family_file"), record.get("family")):
        if not candidate:
            continue
        try:
            fam = families.load_family(candidate)
        except (TaskError, FileNotFoundError, OSError):
            continue
        if fam.hash == record.get("family_hash"):
            return fam
    raise UserError(f"--run {run_dir}: the family it trained on ({record.get('family')!r}, hash "
                    f"{str(record.get('family_hash'))[:16]}) is neither at {record.get('family_file')} nor shipped")


def replay_arena_run(run_dir: "str | Path", out: "str | Path | None" = None, split: str = "test",
                     n: int | None = None, ids: Sequence[int] | None = None, seed: int = 0) -> dict[str, Any]:
    """A trained arena cell's ``model.zip`` (else ``checkpoint.zip``) across arenas of its family's
    ``split`` (default: the first :data:`DEFAULT_ARENAS` test arenas); default out ``RUN/replay_arenas.rrd``."""
    run_dir = Path(run_dir)
    if not is_arena_run(run_dir):
        raise UserError(f"--run {run_dir}: not an arena family's cell (no 'arenas' in its config.json)")
    fam = run_family(run_dir)
    model = run_dir / "model.zip" if (run_dir / "model.zip").exists() else run_dir / "checkpoint.zip"
    if not model.is_file():
        raise UserError(f"--run {run_dir}: no model.zip or checkpoint.zip")
    summary = record_arena_episodes(fam, model, out or run_dir / "replay_arenas.rrd", split, n, ids, seed,
                                    name=f"{fam.name} ({split}): {run_dir.parent.name}/{run_dir.name} "
                                         f"({model.name})")
    return {**summary, "model": str(model)}


def _parse_ids(text: str) -> list[int]:
    try:
        ids = [int(v) for v in text.replace(" ", "").split(",") if v]
    except ValueError:
        raise UserError(f"--arena-ids must be comma-separated integers like 1048576,1048577, got {text!r}") from None
    if not ids:
        raise UserError("--arena-ids: give at least one id")
    return ids


def wants_arenas(args: argparse.Namespace) -> bool:
    """Does a ``replay`` command line ask for the arena replay (a family flag, or ``--run`` of an arena cell)?"""
    flags = (args.family, args.split, args.arenas, args.arena_ids)
    return any(v is not None for v in flags) or (args.run is not None and is_arena_run(args.run))


def run_arena_replay(args: argparse.Namespace) -> int:
    """``mbb-suite replay`` with ``--family`` (or ``--run`` of an arena cell): checks the flags (a
    :class:`UserError` naming the flag: exit 2), records, prints one line per episode."""
    given = [f for f, v in (("--family", args.family), ("--split", args.split), ("--arenas", args.arenas),
                            ("--arena-ids", args.arena_ids)) if v is not None]
    if args.task is not None:
        raise UserError(f"{given[0]}: replays a family's arenas; it does not combine with --task (give --family "
                        f"or --task)")
    if args.archive is not None:
        raise UserError("--archive: replay the archived cell with --archive alone, or a family with --family")
    if args.episodes is not None:
        raise UserError("--episodes: with --family every arena gets one episode; choose how many with --arenas N")
    if args.arenas is not None and args.arena_ids is not None:
        raise UserError("--arenas and --arena-ids: give one of them")
    if args.run is None and args.family is None:
        raise UserError(f"{given[0]}: needs --family FAMILY (or --run of an arena family's cell)")
    ids = _parse_ids(args.arena_ids) if args.arena_ids is not None else None
    split = args.split or "test"
    if args.run is not None:
        if args.family is not None:
            raise UserError("--family: a --run replays the family its config.json names; drop --family")
        if not is_arena_run(args.run):
            raise UserError(f"--run {args.run}: not an arena family's cell, so --split/--arenas/--arena-ids do not "
                            f"apply (replay it with --run and --episodes)")
        summary = replay_arena_run(args.run, args.out, split, args.arenas, ids, args.seed)
    else:
        fam = _family(args.family)
        out = Path(args.out) if args.out is not None else Path("runs") / f"{fam.name}-{split}.rrd"
        summary = record_arena_episodes(fam, args.policy, out, split, args.arenas, ids, args.seed)
    for k, i in enumerate(summary["arenas"]):
        print(f"episode {k}: arena {i} ({summary['boxes'][k]} boxes, seed {summary['seeds'][k]}): "
              f"{summary['events'][k]} after {summary['steps'][k]} steps, return {summary['returns'][k]:g}")
    goals = sum(e == "goal" for e in summary["events"])
    print(f"wrote {summary['path']} ({summary['family']} {summary['split']}: {goals} of {len(summary['arenas'])} "
          f"reached the goal; series: {', '.join(summary['series'])})")
    print(f"open it with: rerun {summary['path']}")
    return 0
