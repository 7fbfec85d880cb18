"""``python -m api.cli``: the ``paampc`` command."""

import sys

from api.cli import main

if __name__ == "__main__":  # a walk over the package's modules imports this one too
    sys.exit(main())
