"""``python -m coarm`` is the ``coarm`` command."""

import sys

from .cli import console

sys.exit(console())
