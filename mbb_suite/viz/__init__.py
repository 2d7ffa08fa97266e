"""Visualisation of episodes of the suite.

:mod:`mbb_suite.viz.rerun` records episodes of a task into a Rerun ``.rrd`` file (``rerun FILE`` opens
it); it imports ``rerun-sdk`` lazily, so ``import mbb_suite.viz`` stays cheap. :mod:`mbb_suite.viz.training`
re-renders training runs with their values, and :mod:`mbb_suite.viz.replay` is the ``replay`` command over both.
"""

from __future__ import annotations

__all__ = ["record_episodes", "run_episode", "write_recording"]


def __getattr__(name):
    if name in __all__:
        from mbb_suite.viz import rerun as _rerun

        return getattr(_rerun, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
