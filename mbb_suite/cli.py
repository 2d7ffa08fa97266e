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


DEMO_POLICIES = {"car": "vi-greedy", "quadrotor": "random", "trap_goal": "random"}


def _cmd_demo(args) -> int:
    """Build every scene, run one seeded episode per task (the car with the greedy policy on its
    shipped VI solution, the quadrotors with random thrusts), write a PNG and a Rerun recording."""
    from mbb_suite.viz import rerun as viz

    out = Path(args.out)
    for name, policy in DEMO_POLICIES.items():
        png = render_task(name, out / f"{name}.png")
        rrd = out / f"{name}.rrd"
        summary = viz.record_episodes(name, policy, episodes=1, out=rrd, seed=args.seed)
        print(f"{name:10s} {policy} episode: {summary['steps'][0]} steps, event {summary['events'][0]!r}, "
              f"return {summary['returns'][0]:+.0f}")
        print(f"{'':10s} picture  {png}")
        print(f"{'':10s} replay   {rrd}   (open: rerun {rrd})")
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

    p = sub.add_parser("demo", help="render each task and record one episode per task to Rerun")
    p.add_argument("--out", default="runs/demo")
    p.add_argument("--seed", type=int, default=0)
    p.set_defaults(func=_cmd_demo)

    from mbb_suite import mpc, vi
    from mbb_suite.experiments import curves, evaluate, paper, runner, sweep
    from mbb_suite.value import fit
    from mbb_suite.viz import rerun as viz

    vi.add_vi_parser(sub)
    mpc.add_mpc_parser(sub)
    fit.add_fit_parser(sub)
    runner.add_train_parser(sub)
    evaluate.add_eval_parser(sub)
    sweep.add_sweep_parser(sub)
    curves.add_curves_parser(sub)
    paper.add_figure_parser(sub)
    viz.add_replay_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    import mbb_suite  # noqa: F401  (sets MUJOCO_GL, registers the envs)

    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
