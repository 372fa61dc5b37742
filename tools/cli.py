"""``twip``: the command line. Each subcommand is a thin module over the packages.

Exit codes: 0 success, 1 a run failed or a check did not hold, 2 bad usage or bad input (an
optional library the command needs and the extra that brings it included: tools/extras.py).

Building the parser imports no optional library (python-control, numba, matplotlib, ...): each
``cmd_*`` module imports what its command runs inside the command, so ``twip --help`` and the
robot's commands (check, doctor, bringup) work on the plain install (``tests/test_cli_plain.py``).
"""

from __future__ import annotations

import argparse
import sys

from . import (
    cmd_bench,
    cmd_bringup,
    cmd_busload,
    cmd_campaign,
    cmd_check,
    cmd_compare,
    cmd_doctor,
    cmd_export,
    cmd_faults,
    cmd_gains,
    cmd_live,
    cmd_run,
    cmd_scenarios,
    cmd_soak,
    cmd_worlds,
)
from .errors import UsageError
from .extras import missing_extra

COMMANDS = (
    cmd_scenarios,
    cmd_compare,
    cmd_campaign,
    cmd_check,
    cmd_gains,
    cmd_run,
    cmd_faults,
    cmd_soak,
    cmd_busload,
    cmd_bench,
    cmd_bringup,
    cmd_doctor,
    cmd_export,
    cmd_live,
    cmd_worlds,
)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="twip",
        description="TWIP balancing controller (Kim & Kwon 2022): run the seed's scenarios, compare "
        "the PID, conventional NDOB and proposed NDOB + pitch reference controllers.",
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for mod in COMMANDS:
        mod.add_subparser(sub)
    return p


def main(argv=None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except UsageError as e:
        print(f"twip {args.command}: error: {e}", file=sys.stderr)
        return 2
    except RuntimeError as e:  # a run over the bus failed (tools.busrun.RunError)
        print(f"twip {args.command}: error: {e}", file=sys.stderr)
        return 1
    except ValueError as e:  # parameter and scenario validation errors name the field
        print(f"twip {args.command}: error: {e}", file=sys.stderr)
        return 2
    except ImportError as e:  # an optional library this command needs (tools/extras.py)
        missing = missing_extra(e)
        if missing is None:
            raise
        print(f"twip {args.command}: error: {missing}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"twip {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
