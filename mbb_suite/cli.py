"""The ``mbb-suite`` command line: ``mbb-suite <command> --help`` for each command."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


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
    state = [float(v) for v in args.state.split(",")] if args.state else None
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


def _cmd_demo(args) -> int:
    """The main job at a small budget: PPO baseline vs VI-fixed on the car, trained side by side, with
    their learning curve, Rerun recordings of training and of the trained MBB policy, a picture of
    every task and an episode of the greedy policy on the shipped VI solution."""
    from mbb_suite.experiments import curves
    from mbb_suite.experiments.sweep import Sweep, run_sweep
    from mbb_suite.viz import rerun as viz
    from mbb_suite.viz.training import replay_run

    out = Path(args.out)
    for name in ("car", "quadrotor", "trap_goal"):
        print(f"picture   {render_task(name, out / f'{name}.png')}")
    greedy = viz.record_episodes("car", "vi-greedy", episodes=1, out=out / "car_vi_greedy.rrd", seed=args.seed)
    print(f"car VI-greedy episode: {greedy['events'][0]} after {greedy['steps'][0]} steps -> {greedy['path']}")

    task = args.task
    sweep = Sweep(name="demo", path=out, tasks=(task,), algos=("ppo",), variants=("baseline", "vi-fixed"),
                  lams=(args.lam,), seeds=(args.seed,), timesteps=args.timesteps, out=str(out / "results"),
                  eval_every=max(1024, args.timesteps // 5), eval_episodes=2,
                  replay_every=max(1, args.timesteps // 1024 // 4), replay_episodes=1)
    print(f"training PPO baseline and vi-fixed (lambda {args.lam:g}) on {task} for {args.timesteps} steps each ...")
    for status in run_sweep(sweep, workers=2):
        if status["status"] == "failed":
            print(f"error: {status['cell']}: {status['error']}")
            return 1
    cells = {v: out / "results" / task / f"ppo-{v}-lam{args.lam:g}" for v in sweep.variants}
    curve = curves.plot_cells(cells, out / f"{task}_curve.png", title=f"{task}, λ = {args.lam:g}, {args.timesteps} "
                                                                      f"steps, seed {args.seed}")
    replay = replay_run(cells["vi-fixed"] / f"seed{args.seed}", episodes=2, seed=args.seed,
                        out=out / f"{task}_vi-fixed.rrd")
    for variant, cell in cells.items():
        _, returns, _ = curves.load_cell(cell)
        print(f"{variant:9s} average return of the last 100 episodes: {returns[0, -1]:+.0f}   "
              f"training recording: {cell / f'seed{args.seed}' / 'replay.rrd'}")
    print(f"learning curve  {curve}  (numbers: {curve.with_suffix('.csv')})")
    print(f"trained vi-fixed policy: {', '.join(replay['events'])} -> {replay['path']}  (open: rerun {replay['path']})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="mbb-suite", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    p = sub.add_parser("tasks", help="list the shipped tasks")
    p.set_defaults(func=_cmd_tasks)

    p = sub.add_parser("render", help="render a task's scene to a PNG")
    p.add_argument("--task", default="car", help="task name or path to a .toml")
    p.add_argument("--out", required=True)
    p.add_argument("--state", help="comma-separated low-dim state (default: centre of the start region)")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=480)
    p.set_defaults(func=_cmd_render)

    p = sub.add_parser("scene", help="print or save the composed MJCF of a task")
    p.add_argument("--task", default="car")
    p.add_argument("--out")
    p.set_defaults(func=_cmd_scene)

    p = sub.add_parser("demo", help="train PPO baseline vs VI-fixed on the car (small budget), plot, record")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--timesteps", type=int, default=30720, help="steps per arm (default 30 iterations)")
    p.add_argument("--lam", type=float, default=0.95, help="GAE lambda of both arms")
    p.add_argument("--task", default="car", choices=["car", "quadrotor", "trap_goal"],
                   help="task of the training comparison (trap_goal shows VI-fixed learning faster in ~1 min)")
    p.set_defaults(func=_cmd_demo)

    from mbb_suite import mpc, vi
    from mbb_suite.experiments import curves, evaluate, paper, preflight, runner, sweep
    from mbb_suite.value import fit
    from mbb_suite.viz import rerun as viz

    vi.add_vi_parser(sub)
    mpc.add_mpc_parser(sub)
    fit.add_fit_parser(sub)
    runner.add_train_parser(sub)
    evaluate.add_eval_parser(sub)
    preflight.add_preflight_parser(sub)
    sweep.add_sweep_parser(sub)
    curves.add_curves_parser(sub)
    paper.add_figure_parser(sub)
    viz.add_replay_parser(sub)
    for name, command in sub.choices.items():   # every command that takes --task takes task variants too
        dests = {action.dest for action in command._actions}
        if "task" in dests and "set" not in dests and name != "demo":
            command.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                                 help="override a task-file setting (repeatable), e.g. --set robot.mass=1.25 "
                                      "--set action.low=[5,5]")
    return parser


def main(argv: list[str] | None = None) -> int:
    import mbb_suite  # noqa: F401  (sets MUJOCO_GL, registers the envs)

    args = build_parser().parse_args(argv)
    if getattr(args, "set", None) and args.command not in ("train", "demo"):
        from mbb_suite import task as task_lib

        args.task = task_lib.load(args.task, args.set)   # commands take a name, a path or a loaded Task
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
