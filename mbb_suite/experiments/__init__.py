"""Experiments: the training runner (``mbb-suite train``), policy evaluation, sweeps and figures."""
