"""``python -m jaxneedle``: the command line, see `jaxneedle.cli`."""

from jaxneedle.cli import run

run()
