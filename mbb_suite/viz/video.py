"""``mbb-suite video --run DIR | --archive ID --out x.mp4|x.gif``: episodes of a trained policy as a video.

Each frame is MuJoCo's offscreen renderer (``mujoco.Renderer``, the env's :meth:`render_frame`, headless
under ``MUJOCO_GL=egl``) after every ``--every``-th step; the policy is the run's deterministic one
(``model.zip``). A ``.gif`` is written with Pillow, an ``.mp4`` (H.264) with imageio and the ffmpeg
binary that ``imageio-ffmpeg`` ships: no system ffmpeg. ``--strip N --out x.png`` writes one PNG instead:
N frames side by side (2-pixel white gaps), evenly spaced over the rendered frames from the first (the
reset) to the last (the episode's end), the README's picture of a trained policy. ``--archive ID``
first rebuilds the archived cell in a temporary folder (:func:`mbb_suite.experiments.archive.materialised`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from mbb_suite.io.checks import UserError, check_int

FORMATS = (".gif", ".mp4")
STRIP_GAP = 2        # white pixels between the frames of a strip
MAX_STRIP = 32


def episode_frames(run_dir: "str | Path", episodes: int = 1, seed: int = 0, width: int = 480, height: int = 480,
                   every: int = 1) -> tuple[list[np.ndarray], dict]:
    """``(frames, summary)``: RGB frames of ``episodes`` deterministic episodes of the run's policy."""
    from mbb_suite import envs
    from mbb_suite.experiments.policies import ModelPolicy
    from mbb_suite.viz.training import recorded_task

    run_dir = Path(run_dir)
    if not (run_dir / "config.json").is_file():
        raise FileNotFoundError(f"{run_dir}: not a training run (no config.json)")
    task = recorded_task(json.loads((run_dir / "config.json").read_text()), run_dir)
    policy = ModelPolicy(run_dir)
    env = envs.make(task, width=width, height=height)
    frames, events, returns = [], [], []
    try:
        for k in range(episodes):
            obs, info = env.reset(seed=seed + k)
            frames.append(env.render_frame())
            done, total, step = False, 0.0, 0
            while not done:
                obs, reward, terminated, truncated, info = env.step(policy(obs))
                total, step, done = total + reward, step + 1, terminated or truncated
                if step % every == 0 or done:
                    frames.append(env.render_frame())
            events.append(info["event"])
            returns.append(float(total))
    finally:
        env.close()
    return frames, {"task": task.name, "events": events, "returns": returns, "fps": env.metadata["render_fps"]}


def write_video(frames: list[np.ndarray], out: "str | Path", fps: float) -> Path:
    """``frames`` as a GIF (Pillow) or an MP4 (imageio + imageio-ffmpeg), by ``out``'s suffix."""
    out = Path(out)
    if out.suffix.lower() not in FORMATS:
        raise UserError(f"--out {out}: expected a .gif or .mp4 file")
    if not frames:
        raise UserError("no frames to write")
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix.lower() == ".gif":
        from PIL import Image

        images = [Image.fromarray(np.asarray(f, dtype=np.uint8)) for f in frames]
        images[0].save(out, save_all=True, append_images=images[1:], duration=max(20, round(1000 / fps)), loop=0)
    else:
        import imageio.v2 as imageio

        with imageio.get_writer(out, fps=fps, codec="libx264", quality=7, macro_block_size=16,
                                ffmpeg_log_level="error") as writer:
            for frame in frames:
                writer.append_data(np.asarray(frame, dtype=np.uint8))
    return out


def strip_image(frames: list[np.ndarray], n: int, gap: int = STRIP_GAP) -> np.ndarray:
    """``n`` of ``frames`` side by side (``gap`` white columns between them), evenly spaced from the first
    frame to the last (all of them where there are fewer than ``n``)."""
    check_int("--strip", n, 2, MAX_STRIP)
    if not frames:
        raise UserError("no frames to write")
    picked = [frames[i] for i in sorted(set(np.linspace(0, len(frames) - 1, n).round().astype(int).tolist()))]
    height = picked[0].shape[0]
    white = np.full((height, gap, 3), 255, dtype=np.uint8)
    parts = []
    for k, frame in enumerate(picked):
        parts += ([white] if k else []) + [np.asarray(frame, dtype=np.uint8)[..., :3]]
    return np.concatenate(parts, axis=1)


def write_strip(frames: list[np.ndarray], out: "str | Path", n: int) -> Path:
    """:func:`strip_image` of ``frames`` as a PNG (Pillow)."""
    from PIL import Image

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise UserError(f"--out {out}: --strip writes a .png file")
    image = strip_image(frames, n)
    out.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(image).save(out, optimize=True)
    return out


def record_video(run_dir: "str | Path", out: "str | Path", episodes: int = 1, seed: int = 0, width: int = 480,
                 height: int = 480, every: int = 1, strip: "int | None" = None) -> dict:
    """Render ``episodes`` of the run in ``run_dir`` into ``out`` (``.gif`` or ``.mp4``; ``strip``: ``strip``
    frames side by side in a ``.png``, :func:`strip_image`); returns a summary."""
    check_int("--episodes", episodes, 1)
    check_int("--every", every, 1)
    check_int("--width", width, 16, 4096)
    check_int("--height", height, 16, 4096)
    if strip is not None:
        check_int("--strip", strip, 2, MAX_STRIP)
        if Path(out).suffix.lower() != ".png":
            raise UserError(f"--out {out}: --strip writes a .png file")
    elif Path(out).suffix.lower() not in FORMATS:
        raise UserError(f"--out {out}: expected a .gif or .mp4 file (or --strip N with a .png)")
    frames, summary = episode_frames(run_dir, episodes, seed, width, height, every)
    if strip is not None:
        return {**summary, "path": str(write_strip(frames, out, strip)), "frames": min(strip, len(frames))}
    path = write_video(frames, out, summary["fps"] / every)
    return {**summary, "path": str(path), "frames": len(frames)}


def add_video_parser(subparsers) -> None:
    p = subparsers.add_parser("video", help="render episodes of a trained run (or an archived cell) to an MP4 or GIF",
                              description=__doc__.split("\n\n")[0])
    source = p.add_mutually_exclusive_group(required=True)
    source.add_argument("--run", help="a training run folder (results/<task>/<cell>/seed<k>)")
    source.add_argument("--archive", metavar="ID", help="an archived cell (`mbb-suite archive list`)")
    p.add_argument("--out", required=True, help="output .mp4 or .gif (.png with --strip)")
    p.add_argument("--strip", type=int, metavar="N", help=f"write N frames (2-{MAX_STRIP}) side by side into a .png, "
                                                          "evenly spaced from the reset to the episode's end")
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--seed", type=int, default=0, help="episode k resets with seed + k")
    p.add_argument("--every", type=int, default=1, help="keep every N-th step's frame (smaller files)")
    p.add_argument("--width", type=int, default=480)
    p.add_argument("--height", type=int, default=480)
    p.add_argument("--root", help="archive folder for --archive (default: $MBB_ARCHIVE, else baselines/archive)")
    p.set_defaults(func=_run_video)


def _run_video(args) -> int:
    def run(folder):
        return record_video(folder, args.out, args.episodes, args.seed, args.width, args.height, args.every,
                            args.strip)

    if args.archive:
        from mbb_suite.experiments.archive import materialised

        with materialised(args.archive, args.root) as folder:
            summary = run(folder)
    else:
        summary = run(args.run)
    returns = ", ".join(f"{r:+.1f}" for r in summary["returns"])
    print(f"{summary['task']}: {', '.join(summary['events'])} (return {returns})")
    print(f"wrote {summary['path']} ({summary['frames']} frames)")
    return 0
