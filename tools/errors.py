"""The command line's error for bad input (``twip``'s exit code 2), shared by :mod:`tools.cli` and
every ``tools/cli/<command>.py`` subcommand without either importing the other."""

from __future__ import annotations


class UsageError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


def plain(doc: str) -> str:
    """A docstring's first paragraph as --help prints it: without RST markup (``x``, :mod:`x`)."""
    import re

    text = doc.split("\n\n")[0]
    text = re.sub(r":(?:mod|func|class|meth|attr):`~?([^`]+)`", r"\1", text)
    return text.replace("``", "")
