"""``twip``: the command line. Each subcommand is a thin module over the packages: one module per
command in this package (``add_subparser(sub)`` and its ``_do_<command>(args)``, as cantools'
subparsers), the options several share in :mod:`tools.cli.options`; the library they call is
``tools`` itself. A new command is a module here and one line in :data:`COMMANDS`.

Exit codes: 0 success, 1 a run failed or a check did not hold, 2 bad usage or bad input (an
optional library the command needs and the extra that brings it included: tools/extras.py).

Building the parser imports no optional library (python-control, numba, matplotlib, ...): each
command module imports what its command runs inside the command, so ``twip --help`` and the
robot's commands (check, doctor, bringup) work on the plain install (``tests/test_cli_plain.py``).
"""

from __future__ import annotations

import argparse
import importlib
import sys

from ..errors import UsageError
from ..extras import missing_extra

#: the command modules of this package, in the order of ``twip --help`` (the order of GROUPS): one
#: line per command
COMMANDS = (
    "scenarios",
    "run",
    "compare",  # compare and demo
    "campaign",
    "faults",
    "worlds",
    "check",
    "gains",
    "doctor",
    "bringup",
    "identify",
    "host",  # twip host, the operator's program
    "tune",  # the firmware's parameters over the bus
    "live",
    "export",
    "busload",
    "bench",
    "soak",
)

#: ``twip --help``'s groups of commands: every command in one (tests/test_help_paths.py)
GROUPS = (
    ("on the simulator", ("scenarios", "run", "compare", "demo", "campaign", "faults", "worlds")),
    ("on a robot", ("check", "gains", "doctor", "bringup", "identify", "host", "tune", "live")),
    ("analysis of recorded runs and of the bus", ("export", "busload")),
    ("developer (timing, endurance)", ("bench", "soak")),
)


def _grouped(sub) -> str:
    """The commands' one-line helps under GROUPS' titles, for ``twip --help``."""
    import shutil
    import textwrap

    helps = {a.dest: a.help or "" for a in sub._choices_actions}
    width = max(len(n) for n in helps) + 2
    cols = max(60, shutil.get_terminal_size((100, 24)).columns - 2)  # as argparse wraps

    def entry(n, h):
        return textwrap.fill(
            h, cols, initial_indent=f"    {n:<{width}}", subsequent_indent=" " * (4 + width), break_on_hyphens=False
        )

    lines = ["commands:"]
    for title, names in GROUPS:
        lines.append(f"  {title}:")
        lines.extend(entry(n, helps.pop(n)) for n in names)
    if helps:  # a command no group names (a test holds GROUPS complete)
        lines.append("  other:")
        lines.extend(entry(n, h) for n, h in helps.items())
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="twip",
        usage="twip [-h] COMMAND [options]",
        description="TWIP balancing controller (Kim & Kwon 2022): run the seed's scenarios, compare "
        "the three controllers (pid: PID; ndob: the conventional NDOB; ndob-pitchref: the proposed NDOB + "
        "pitch reference), set up and check a robot. 'twip COMMAND --help' for a command's options.",
        formatter_class=_Formatter,
    )
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True, help=argparse.SUPPRESS, prog="twip")
    for name in COMMANDS:
        importlib.import_module(f"{__name__}.{name}").add_subparser(sub)
    p.epilog = _grouped(sub)
    return p


class _Formatter(argparse.HelpFormatter):
    """Wraps the description, and prints the epilog (the grouped commands) as it is."""

    def _fill_text(self, text, width, indent):
        if text.startswith("commands:"):
            return text
        return super()._fill_text(text, width, indent)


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
