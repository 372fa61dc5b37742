"""``python -m tools.cli``: the ``twip`` command."""

import sys

from . import main

sys.exit(main())
