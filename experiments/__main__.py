"""``python -m experiments`` = the ``brachiation`` console script."""

import sys

from .cli import main

sys.exit(main())
