"""``python -m coarm`` is the ``coarm`` command."""

from .cli import run_console

run_console()
