"""``python -m pldt_bench.cli``: the same command line as the ``pldt-bench`` script."""

import sys

from pldt_bench.cli import main

sys.exit(main())
