"""``python -m api.cli``: the ``paampc`` command."""

import sys

from api.cli import main

sys.exit(main())
