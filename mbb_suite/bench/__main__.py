"""``python -m mbb_suite.bench``: the benchmarks' command line (:func:`mbb_suite.bench.cli.main`)."""

import sys

from mbb_suite.bench.cli import main

sys.exit(main())
