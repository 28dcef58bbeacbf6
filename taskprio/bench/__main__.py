"""``python -m taskprio.bench``."""

import sys

from taskprio.bench import main

sys.exit(main(sys.argv[1:]))
