"""The command line's error for bad input (``twip``'s exit code 2), shared by :mod:`tools.cli` and
every ``tools/cmd_*.py`` subcommand without either importing the other."""

from __future__ import annotations


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""
