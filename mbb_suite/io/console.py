"""What reaches the console: progress lines (:func:`progress_bar`, :func:`interactive`) and MuJoCo's
warnings (:func:`quiet_mujoco_log`: to the console only, not to ``MUJOCO_LOG.TXT`` in the working directory)."""

from __future__ import annotations

import sys


def quiet_mujoco_log() -> None:
    """MuJoCo's default log handler appends every warning to ``MUJOCO_LOG.TXT`` in the current working
    directory; turn the file off (the warnings still reach the console). Harmless to call repeatedly;
    a MuJoCo without ``MjLogConfig`` is left alone."""
    try:
        import mujoco

        config = mujoco.MjLogConfig.get()
        if config.logto_file:
            config.logto_file = False
            config.set()
    except (ImportError, AttributeError):
        pass


class _LineBar:
    """The part of tqdm's interface the suite uses, printing one plain line per update (for logs)."""

    def __init__(self, iterable, desc: str, total, unit: str, initial: int = 0):
        self.iterable, self.desc, self.unit, self.n = iterable, desc, unit, initial
        self.total = total if total is not None else (len(iterable) if hasattr(iterable, "__len__") else None)
        self.postfix = ""

    def __iter__(self):
        for item in self.iterable:
            yield item
            self.update(1)

    def update(self, n: int = 1) -> None:
        self.n += n
        total = f"/{self.total}" if self.total is not None else ""
        print(f"{self.desc}: {self.n}{total} {self.unit}{self.postfix}", file=sys.stderr, flush=True)

    def set_postfix(self, **values) -> None:
        self.postfix = "  " + " ".join(f"{k}={v}" for k, v in values.items())

    def close(self) -> None:
        pass


def progress_bar(iterable=None, *, desc: str, total=None, unit: str = "it", enabled: bool = True,
                 initial: int = 0, **tqdm_kwargs):
    """A tqdm bar on a terminal; in a log (stderr not a terminal) one plain line per update instead of
    a stream of carriage returns; nothing when not ``enabled``."""
    from tqdm import tqdm

    if not enabled:
        return tqdm(iterable, total=total, disable=True)
    if sys.stderr.isatty():
        return tqdm(iterable, desc=desc, total=total, unit=unit, initial=initial, **tqdm_kwargs)
    return _LineBar(iterable if iterable is not None else (), desc, total, unit, initial)


def interactive() -> bool:
    """Whether progress goes to a terminal (inner, fine-grained bars are shown only there)."""
    return sys.stderr.isatty()
