"""The ``mbb-suite`` command line: ``mbb-suite <command> --help`` for each command.

Errors. A *user error* prints one line ``error: <message>`` to stderr and exits 2: a bad argument
(:class:`mbb_suite.io.checks.UserError`, e.g. ``--lam must be in [0, 1], got 1.5``), a bad task or sweep
file (:class:`mbb_suite.task.TaskError`), an artifact that does not match the task or is missing
(the loaders' ``ValueError`` / ``FileNotFoundError``). These are exactly the exception types
:data:`USER_ERRORS` (``ValueError`` covers ``UserError`` and ``TaskError``); anything else is a bug
and shows its traceback. ``mbb-suite --debug <command> ...`` shows the traceback of user errors too.
A signal (Ctrl-C, SIGTERM) stops the long commands (train, sweep, mpc, figure, demo) after they
saved their work: ``interrupted: <what was kept>``, exit 130; the same command resumes.

Start-up. Building the parser imports no heavy library (torch, stable-baselines3, CasADi, Rerun,
matplotlib, numba): a command's module is imported only when that command runs or shows its help.

Footprint. Nothing is written outside the chosen output folders: MuJoCo's ``MUJOCO_LOG.TXT`` is
turned off (its warnings still reach the console), training gives SB3 a logger without a folder
(no ``$TMPDIR/SB3-*``), and writing ``.rrd`` recordings touches no Rerun config; the Rerun *viewer*
(``rerun FILE``, started by you) keeps its analytics settings in ``~/.config/rerun/analytics.json``:
``rerun analytics disable`` opts out.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback
from pathlib import Path

from mbb_suite.io.checks import check_int, check_number
from mbb_suite.io.console import quiet_mujoco_log

USER_ERRORS = (ValueError, FileNotFoundError)   # UserError and TaskError are ValueErrors


def _save_png(path: Path, frame) -> None:
    import matplotlib.image

    path.parent.mkdir(parents=True, exist_ok=True)
    matplotlib.image.imsave(path, frame)


def render_task(task: str, out: Path, state=None, width: int = 480, height: int = 480) -> Path:
    """Render a task's scene (robot at ``state`` or at the centre of its start region) to a PNG."""
    import numpy as np

    from mbb_suite import envs

    env = envs.make(task, width=width, height=height)
    t = env.task
    start = np.asarray(state, dtype=float) if state is not None else 0.5 * (t.start_low + t.start_high)
    env.reset(options={"state": start})
    _save_png(out, env.render_frame())
    env.close()
    return out


def _cmd_tasks(args) -> int:
    from mbb_suite import envs, task as task_lib

    for name in task_lib.available():
        t = task_lib.load(name)
        env_id = envs.ENV_IDS.get(name, f"gym.make(<{t.robot.name} id>, task={str(t.path)!r})")
        print(f"{name:10s} {env_id:18s} {t.robot.name:9s} obs {t.obs_dim:2d}  {t.description}")
    return 0


def _cmd_render(args) -> int:
    check_int("--width", args.width, 1, 8192)
    check_int("--height", args.height, 1, 8192)
    if args.family:
        from mbb_suite.viz.arenas import parse_grid, render_arenas

        out = render_arenas(args.family, args.split, parse_grid(args.grid), Path(args.out), min(args.width, 240))
        print(f"wrote {out}")
        return 0
    try:
        state = [float(v) for v in args.state.split(",")] if args.state else None
    except ValueError:
        raise ValueError(f"--state must be comma-separated numbers, got {args.state!r}") from None
    out = render_task(args.task, Path(args.out), state, args.width, args.height)
    print(f"wrote {out}")
    return 0


def _cmd_scene(args) -> int:
    from mbb_suite import scene

    xml = scene.to_xml(args.task)
    if args.out:
        Path(args.out).write_text(xml)
        print(f"wrote {args.out}  (view it: python -m mujoco.viewer --mjcf={args.out})")
    else:
        sys.stdout.write(xml)
    return 0


def _cmd_view(args) -> int:
    """dm_control's interactive viewer on the task's suite env (``mbb_suite.suite``); needs a display."""
    import os

    name = getattr(args.task, "name", args.task)
    if not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        raise ValueError(f"mbb-suite view needs a display, and neither DISPLAY nor WAYLAND_DISPLAY is set: record "
                         f"episodes instead (mbb-suite replay --task {name} --out {name}.rrd) and open the .rrd in "
                         f"Rerun, also in a browser without a GPU (docs/tasks.md, 'Viewing without a display')")
    os.environ["MUJOCO_GL"] = "glfw"          # dm_control's viewer draws with GLFW (set before dm_control loads)
    import numpy as np
    from dm_control import viewer

    from mbb_suite import suite

    rng = np.random.default_rng(args.seed)
    policy = (lambda timestep: rng.uniform(-1.0, 1.0, 2)) if args.policy == "random" else None   # None: action 0
    viewer.launch(lambda: suite.load(args.task, task_kwargs={"random": args.seed}), policy=policy,
                  title=f"mbb-suite {name}")
    return 0


def _cmd_demo(args) -> int:
    """The main job at a small budget: PPO baseline vs VI-fixed on Car-v1, trained side by side, with
    their learning curve and final success, Rerun recordings of training and of the trained MBB
    policy, a picture of every task (Trap-Goal too) and an episode of the greedy policy on the shipped
    VI solution. VI-fixed uses the reference's car V^M (its raw grid, ``vm_source=reference-grid``);
    both arms the ``fair`` machinery."""
    check_int("--timesteps", args.timesteps, 1)
    check_number("--lam", args.lam, 0.0, 1.0)
    check_int("--seed", args.seed, 0, 2**32 - 1)
    from mbb_suite.experiments import curves
    from mbb_suite.experiments.runner import RunConfig
    from mbb_suite.experiments.sweep import run_cells
    from mbb_suite.viz import rerun as viz
    from mbb_suite.viz.training import replay_run

    out = Path(args.out)
    for name in ("car", "quadrotor", "trap_goal"):
        print(f"picture   {render_task(name, out / f'{name}.png')}")
    greedy = viz.record_episodes("car", "vi-greedy", episodes=1, out=out / "car_vi_greedy.rrd", seed=args.seed)
    print(f"car VI-greedy episode: {greedy['events'][0]} after {greedy['steps'][0]} steps -> {greedy['path']}")

    task, options = args.task, {"vm_source": args.vm_source}
    cells = [RunConfig(task=task, variant=variant, lam=args.lam, seed=args.seed, timesteps=args.timesteps,
                       out=str(out / "results"), eval_every=max(1024, args.timesteps // 5), eval_episodes=2,
                       replay_every=max(1, args.timesteps // 1024 // 4), replay_episodes=1,
                       protocol_options=options)
             for variant in ("baseline", "vi-fixed")]
    print(f"training PPO baseline and vi-fixed (lambda {args.lam:g}, V^M: {args.vm_source}) on {task} for "
          f"{args.timesteps} steps each ...")
    for status in run_cells(cells, "demo", workers=2):
        if status["status"] == "failed":
            print(f"error: {status['cell']}: {status['error']}")
            return 1
    dirs = {c.variant: c.run_dir().parent for c in cells}
    curve = curves.plot_cells(dirs, out / f"{task}_curve.png", title=f"{task}, λ = {args.lam:g}, {args.timesteps} "
                                                                     f"steps, seed {args.seed}")
    # the best of 5 deterministic evaluation episodes, labelled as such: one episode of a partly trained
    # policy can show a collision while the curve shows goals
    replay = replay_run(dirs["vi-fixed"] / f"seed{args.seed}", episodes=1, seed=args.seed,
                        out=out / f"{task}_vi-fixed.rrd", best_of=5)
    for variant, cell in dirs.items():
        _, returns, _ = curves.load_cell(cell)
        _, success, _ = curves.load_cell(cell, "success_rate")
        print(f"{variant:9s} last 100 episodes: average return {returns[0, -1]:+.0f}, success {success[0, -1]:.0%}   "
              f"training recording: {cell / f'seed{args.seed}' / 'replay.rrd'}")
    print(f"learning curve  {curve}  (numbers: {curve.with_suffix('.csv')})")
    print(f"trained vi-fixed policy, {replay['chosen']}: {', '.join(replay['events'])} (return "
          f"{replay['returns'][0]:+.0f}) -> {replay['path']}  (open: rerun {replay['path']})")
    print("training is deterministic on one machine, not across CPUs: the range over seeds 0-4 measured here is "
          "in docs/results.md (the demo)")
    return 0


# Commands whose modules import heavy libraries: name -> (module, parser function, help). The module
# is imported only for the command being run (tests/test_cli.py checks the help against the modules).
LAZY_COMMANDS = {
    "vi": ("mbb_suite.vi", "add_vi_parser", "solve the grid value iteration V^M of a task's reduced model"),
    "mpc": ("mbb_suite.mpc.data", "add_mpc_parser",
            "MPC value dataset: solve problem (15) from sampled free starts, label the states with their "
            "discounted return, render the rays, save an .npz (resumable)"),
    "fit": ("mbb_suite.value.fit", "add_fit_parser", "train the MLP V^M on VI samples or a labelled MPC dataset"),
    "import-reference": ("mbb_suite.value.reference", "add_import_reference_parser",
                         "convert the reference code's car V^M (baselines/reference/) into suite artifacts"),
    "train": ("mbb_suite.experiments.runner", "add_train_parser",
              "train PPO/TD3 with or without V^M (one resumable cell)"),
    "eval": ("mbb_suite.experiments.evaluate", "add_eval_parser",
             "evaluate a policy (random, vi-greedy, mpc or a model.zip)"),
    "ablations": ("mbb_suite.experiments.ablations_archived", "add_ablations_parser",
                  "the ablation study: which setting causes the MBB effect (trains its cells, then writes the table and figure)"),
    "sweep": ("mbb_suite.experiments.sweep", "add_sweep_parser",
              "run a sweep file (tasks x algos x variants x lambdas x seeds)"),
    "curves": ("mbb_suite.experiments.curves", "add_curves_parser",
               "plot learning curves (IQM over seeds with a 95-percent bootstrap CI band) of result cells"),
    "figure": ("mbb_suite.experiments.paper", "add_figure_parser",
               "reproduce a figure/table of the paper (runs its sweep, then plots)"),
    "replay": ("mbb_suite.viz.replay", "add_replay_parser", "record episodes of a task into a Rerun .rrd file"),
}

# The stored evidence (docs/archive.md, D13): the archive of finished cells, runs against it, videos.
LAZY_COMMANDS.update({
    "archive": ("mbb_suite.experiments.archive_cli", "add_archive_parser",
                "the archive of finished cells (baselines/archive): add, verify, list"),
    "compare": ("mbb_suite.experiments.compare", "add_compare_parser",
                "overlay your runs on an archived cell's band (IQM, bootstrap CI)"),
    "video": ("mbb_suite.viz.video", "add_video_parser",
              "render episodes of a trained run (or an archived cell) to an MP4 or GIF"),
})


# Arena families (docs/design.md D12): the arenas of a family's split, their V^M and greedy VI success.
LAZY_COMMANDS.update({
    "arenas": ("mbb_suite.vi.arenas_cli", "add_arenas_parser",
               "list (and precompute the V^M of) the arenas of a family's split"),
    "arenas-experiment": ("mbb_suite.experiments.arenas_cli", "add_arenas_experiment_parser",
                          "PPO baseline vs VI-fixed trained on 1, 10, 100 arenas of a family, evaluated on "
                          "held-out test arenas (make arenas)"),
})


def _add_lazy(sub, names, load) -> None:
    """The real parsers of the commands in ``load`` (None: all), placeholders for the others."""
    for name in names:
        module, function, help_text = LAZY_COMMANDS[name]
        if load is None or name in load:
            getattr(importlib.import_module(module), function)(sub)
        else:
            p = sub.add_parser(name, help=help_text, add_help=False)
            p.add_argument("rest", nargs=argparse.REMAINDER)
            p.set_defaults(func=None, placeholder=True)


def _requested_command(argv: list[str]) -> str | None:
    """The command named on the command line (the first word that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(load: "set[str] | tuple[str, ...] | None" = None) -> argparse.ArgumentParser:
    """The ``mbb-suite`` parser. ``load``: the commands of :data:`LAZY_COMMANDS` to build for real
    (their modules are imported); None builds every command."""
    parser = argparse.ArgumentParser(prog="mbb-suite", description=__doc__.split("\n\n")[0],
                                     epilog="errors: a bad argument, task file or artifact prints one line "
                                            "'error: ...' and exits 2 (--debug: the traceback); a signal stops "
                                            "long commands after saving their work (exit 130)")
    parser.add_argument("--debug", action="store_true", help="show the traceback of errors")
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("tasks", help="list the shipped tasks")
    p.set_defaults(func=_cmd_tasks)

    p = sub.add_parser("render", help="render a task's scene to a PNG")
    p.add_argument("--task", default="car", help="task name or path to a .toml")
    p.add_argument("--out", required=True)
    p.add_argument("--state", help="comma-separated low-dim state (default: centre of the start region)")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--family", help="an arena family (tasks/families/): draw its arenas instead of --task")
    p.add_argument("--split", default="test", choices=["train", "test"], help="the family's split (with --family)")
    p.add_argument("--grid", default="4x4", help="ROWSxCOLS arenas in the picture (with --family)")
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser("scene", help="print or save the composed MJCF of a task")
    p.add_argument("--task", default="car")
    p.add_argument("--out")
    p.set_defaults(func=_cmd_scene)

    p = sub.add_parser("view", help="open dm_control's viewer on a task's suite env (needs a display)")
    p.add_argument("--task", default="car", help="task name or path to a .toml")
    p.add_argument("--policy", default="zero", choices=["zero", "random"], help="actions: 0 (mid-range) or uniform")
    p.add_argument("--seed", type=int, default=0, help="seed of the start states and the random policy")
    p.set_defaults(func=_cmd_view)

    p = sub.add_parser("demo", help="train PPO baseline vs VI-fixed on Car-v1 (60K steps each), plot, record")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=61440, help="steps per arm (default 60 iterations)")
    p.add_argument("--lam", type=float, default=0.95, help="GAE lambda of both arms")
    p.add_argument("--task", default="car", choices=["car", "quadrotor", "trap_goal", "car_v0", "quadrotor_v0", "trap_goal_v0"],
                   help="task of the training comparison")
    p.add_argument("--vm-source", default="reference-grid", choices=["reference-grid", "reference", "suite"],
                   help="VI-fixed's V^M: the reference's car grid (default), its network, or the suite's (D6)")
    p.set_defaults(func=_cmd_demo)

    from mbb_suite.experiments import preflight   # light: numpy only

    _add_lazy(sub, ("vi", "mpc", "fit", "import-reference", "train", "eval"), load)
    preflight.add_preflight_parser(sub)
    _add_lazy(sub, ("sweep", "ablations", "curves", "figure", "replay"), load)
    _add_lazy(sub, ("archive", "compare", "video"), load)
    _add_lazy(sub, ("arenas", "arenas-experiment"), load)
    for name, command in sub.choices.items():   # every command that takes --task takes task variants too
        dests = {action.dest for action in command._actions}
        if "task" in dests and "set" not in dests and name != "demo":
            command.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                                 help="override a task-file setting (repeatable), e.g. --set robot.mass=1.25 "
                                      "--set action.low=[5,5]")
    return parser


def _one_line(exc: BaseException) -> str:
    return " ".join(line.strip() for line in str(exc).splitlines() if line.strip()) or type(exc).__name__


def main(argv: list[str] | None = None) -> int:
    import mbb_suite  # noqa: F401  (sets MUJOCO_GL, registers the envs)

    argv = list(sys.argv[1:] if argv is None else argv)
    command = _requested_command(argv)
    args = build_parser(load={command} & set(LAZY_COMMANDS)).parse_args(argv)
    quiet_mujoco_log()
    try:
        if getattr(args, "set", None) and args.command not in ("train", "demo"):
            from mbb_suite import task as task_lib

            args.task = task_lib.load(args.task, args.set)   # commands take a name, a path or a loaded Task
        return int(args.func(args) or 0)
    except KeyboardInterrupt as exc:   # Interrupted: a signal stopped a long command after it saved its work
        if args.debug:
            traceback.print_exc()
        print(f"interrupted: {_one_line(exc)}" if str(exc) else "interrupted", file=sys.stderr)
        return 130
    except USER_ERRORS as exc:
        if args.debug:
            raise
        print(f"error: {_one_line(exc)}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
