"""``python -m pipeline.cli``: the ``latmos`` command line."""

import sys

from pipeline.cli import main

sys.exit(main())
