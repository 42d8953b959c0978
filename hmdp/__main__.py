"""``python -m hmdp``: the :mod:`hmdp.cli` command line."""

import sys

from hmdp.cli import main

sys.exit(main())
