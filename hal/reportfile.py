"""The final report of twip-fw and twip-sim written to a file (``--report-file``): what ``twip run``
reads when it was killed before it could read the programs' standard output (docs/record.md)."""

from __future__ import annotations

import os


def write_report_file(path: str, line: str) -> None:
    """``line`` + newline into ``path`` atomically (a temporary file renamed)."""
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        f.write(line + "\n")
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
