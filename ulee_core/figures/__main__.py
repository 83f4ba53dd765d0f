import sys

from ulee_core import cli
from ulee_core.figures.rendering import main

sys.exit(cli.run(main))
