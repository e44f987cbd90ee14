"""``python -m coarm`` is the ``coarm`` command."""

import sys

from .cli import main

sys.exit(main())
