"""Pictures of an arena family: ``mbb-suite render --family car_arenas --split test --grid 4x4 --out
arenas.png`` draws the first rows x cols accepted arenas of a split in one image
(:func:`render_arenas`), each the scene's top-down ``overview`` camera (as ``mbb-suite render --task``)
with the robot at the centre of its start region, titled with its id and box count."""

from __future__ import annotations

from pathlib import Path

from mbb_suite.vi.arenas import arena_env


def parse_grid(text: str) -> tuple[int, int]:
    """``"4x4"`` -> ``(4, 4)`` (rows, columns); ``ValueError`` otherwise."""
    try:
        rows, cols = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise ValueError(f"--grid must be ROWSxCOLS like 4x4, got {text!r}") from None
    if not (1 <= rows <= 16 and 1 <= cols <= 16):
        raise ValueError(f"--grid rows and columns must be in [1, 16], got {text!r}")
    return rows, cols


def render_arenas(family: str, split: str, grid: tuple[int, int], out: "str | Path", size: int = 320) -> Path:
    """Render the first ``rows * cols`` accepted arenas of ``split`` into one PNG at ``out``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, cols = grid
    env = arena_env(family, split, n_arenas=rows * cols, width=size, height=size)
    ids = env.catalogue.ids(rows * cols)
    fig, axes = plt.subplots(rows, cols, figsize=(2.2 * cols, 2.35 * rows), squeeze=False)
    for ax, i in zip(axes.ravel(), ids):
        task = env.catalogue.task(i)
        env.reset(options={"arena": i, "state": 0.5 * (task.start_low + task.start_high)})
        ax.imshow(env.render_frame())
        ax.set_title(f"{i} ({len(task.obstacles)} boxes)", fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
    env.close()
    fam = env.family
    fig.suptitle(f"{fam.name} ({split}, generator v{fam.generator.version}): the first {len(ids)} accepted arenas",
                 fontsize=10)
    fig.tight_layout()
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    from PIL import Image   # matplotlib's own dependency: a 128-colour palette keeps the PNG small

    with Image.open(out) as image:
        small = image.convert("RGB").quantize(128)
    small.save(out, optimize=True)
    return out


__all__ = ["parse_grid", "render_arenas"]
