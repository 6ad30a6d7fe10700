"""``python -m jaxneedle``: the command line, see `jaxneedle.cli`."""

import sys

from jaxneedle.cli import main

sys.exit(main())
