"""Reliability helpers of the long jobs (training cells, sweeps, the MPC dataset), one module a concern:

* :mod:`mbb_suite.io.checks`: :class:`~mbb_suite.io.checks.UserError` and the up-front argument checks
  (``check_int``, ``check_number``, ``check_choice``): a bad argument is refused before any work, naming it;
* :mod:`mbb_suite.io.atomic`: atomic writes (``atomic_path``, ``write_text``; ``fsync=True`` for
  checkpoints): a long job never leaves a half-written artifact behind;
* :mod:`mbb_suite.io.locks`: :class:`~mbb_suite.io.locks.FileLock`, one process at a time holds a folder;
* :mod:`mbb_suite.io.signals`: stopping on SIGINT/SIGTERM (``STOP``, ``stop_on_signals``, ``Interrupted``);
* :mod:`mbb_suite.io.workers`: pool workers that stop with their parent (``init_worker_process``,
  ``worker_job``);
* :mod:`mbb_suite.io.console`: progress lines (``progress_bar``, ``interactive``) and MuJoCo's log
  (``quiet_mujoco_log``).

Nothing is re-exported here: import each name from its module.
"""
