"""Run the taskprio benchmark (same code as `taskprio bench`); arguments are passed through.

python benchmarks/run.py [--json] [--quick] [--no-peers] [--ticks N]
"""

import sys

from taskprio.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
