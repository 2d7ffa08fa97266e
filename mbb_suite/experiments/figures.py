"""Figures of the classical stage: the VI value function as a heat map, trajectories over the arena."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from mbb_suite import task as task_lib


EVENT_COLOURS = {"goal": "#1f77b4", "collision": "#d62728", "timeout": "#7f7f7f", "tilt": "#ff7f0e", "trap": "#e377c2"}


def wrap_title(text: str, width_inches: float, fontsize: float = 9) -> str:
    """``text`` wrapped to a figure (or axes) ``width_inches`` wide: about 14 characters per inch at 9 pt."""
    import textwrap

    return textwrap.fill(text, max(40, int(width_inches * 14 * 9 / fontsize)))


def save_figure(fig, out: "str | Path") -> Path:
    """Write a matplotlib figure to ``out`` (folders created) and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out)
    plt.close(fig)
    return out


def arena_axes(ax, task: task_lib.Task):
    import matplotlib.patches as patches

    for box in task.obstacles:
        ax.add_patch(patches.Rectangle(box.low, *(box.high - box.low), color="#9c5b3c", zorder=3))
    def outline(region, **style):   # a goal or trap set (disc or box), unfilled
        style.update(fill=False, zorder=4)
        return (patches.Circle(region.center, region.radius, **style) if region.is_disc
                else patches.Rectangle(region.low, *(region.high - region.low), **style))

    ax.add_patch(outline(task.goal, ec="#2a9d3a", lw=2))
    if task.trap is not None:
        ax.add_patch(outline(task.trap, ec="#e377c2", lw=1.5, ls="--"))
    ax.set_xlim(task.arena_low[0], task.arena_high[0])
    ax.set_ylim(task.arena_low[1], task.arena_high[1])
    ax.set_aspect("equal")


def vi_heatmap(vi_path: "str | Path", task, out: "str | Path", angle: float, resolution: int = 200) -> Path:
    """V^M over the plane at a fixed heading (car) / pitch with zero velocities (quadrotor)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mbb_suite import vi

    task = task_lib.load(task)
    result = vi.load(vi_path, task, None)
    u = np.linspace(task.arena_low[0], task.arena_high[0], resolution)
    v = np.linspace(task.arena_low[1], task.arena_high[1], resolution)
    uu, vv = np.meshgrid(u, v)
    states = np.zeros((uu.size, task.state_dim))
    states[:, task.robot.position_index[0]], states[:, task.robot.position_index[1]] = uu.ravel(), vv.ravel()
    states[:, task.robot.angle_index] = angle
    values = result.value(states).reshape(uu.shape)
    fig, ax = plt.subplots(figsize=(5.2, 4.6), dpi=110)
    mesh = ax.pcolormesh(uu, vv, values, cmap="viridis", shading="auto")
    arena_axes(ax, task)
    fig.colorbar(mesh, ax=ax, label="V^M (env reward units)")
    names = task.robot.state_names
    ax.set_title(f"{task.name}: VI value at {names[task.robot.angle_index]} = {np.rad2deg(angle):.0f}°, "
                 f"γ = {result.gamma}")
    ax.set_xlabel(names[task.robot.position_index[0]])
    ax.set_ylabel(names[task.robot.position_index[1]])
    return save_figure(fig, out)


def trajectories_plot(task, paths: list[np.ndarray], out: "str | Path", title: str = "",
                      outcomes: list[str] | None = None) -> Path:
    """Planar paths ``(T, 2)`` drawn over the arena (e.g. MPC plans or env episodes)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    task = task_lib.load(task)
    fig, ax = plt.subplots(figsize=(4.8, 4.6), dpi=110)
    arena_axes(ax, task)
    colours = EVENT_COLOURS
    for i, p in enumerate(paths):
        c = colours.get(outcomes[i], "#1f77b4") if outcomes else "#1f77b4"
        ax.plot(p[:, 0], p[:, 1], color=c, lw=1.2, alpha=0.8)
        ax.plot(*p[0], "o", color=c, ms=3)
    ax.set_title(title)
    return save_figure(fig, out)
