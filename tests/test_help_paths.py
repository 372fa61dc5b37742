"""Every file path and README section a help text names exists.

Walks the parsers of ``twip`` (every subcommand), ``twip-fw`` and ``twip-sim``: their descriptions,
epilogs, group titles and option helps. A path of the repository's folders (``docs/x.md``,
``examples/x.toml``, ``tests/x.py``, ...) must be a file or folder of the checkout; "the README's
X section" (or "README.md, X") must be a heading of README.md."""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: the folders a help text may point into (a path under any other folder is not checked)
FOLDERS = ("docs", "examples", "tests", "tools", "campaigns", "dbc", "hal", "sim_bus", "firmware_py")
PATH = re.compile(r"\b((?:%s)/[A-Za-z0-9_./-]*[A-Za-z0-9_/])" % "|".join(FOLDERS))
SECTION = re.compile(r"README(?:\.md)?(?:'s)? (?:\"([^\"]+)\"|([A-Z][\w -]*?) section)")


def _texts(parser: argparse.ArgumentParser, name: str):
    """(where, text) of every text ``parser`` and its subparsers print in --help."""
    for t in (parser.description, parser.epilog, parser.usage):
        if t:
            yield name, t
    for g in parser._action_groups:
        for t in (g.title, g.description):
            if t:
                yield name, t
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            for ca in a._choices_actions:
                if ca.help:
                    yield f"{name} {ca.dest}", ca.help
            for sub, sp in a.choices.items():
                yield from _texts(sp, f"{name} {sub}")
        elif a.help and a.help != argparse.SUPPRESS:
            yield f"{name} {'/'.join(a.option_strings) or a.dest}", a.help


def _parsers():
    from firmware_py.main import build_parser as fw_parser
    from sim_bus.main import build_parser as sim_parser
    from tools.cli import build_parser as twip_parser

    return [("twip", twip_parser()), ("twip-fw", fw_parser()), ("twip-sim", sim_parser())]


def _headings() -> set[str]:
    text = (ROOT / "README.md").read_text()
    return {m.group(1).strip() for m in re.finditer(r"^#+ (.+)$", text, re.M)}


def stale_references(texts) -> list[str]:
    """One line per path that is not in the checkout and per README section that is not a heading."""
    headings = _headings()
    bad = []
    for where, text in texts:
        text = " ".join(text.split())
        for m in PATH.finditer(text):
            path = m.group(1).rstrip(".")
            if "<" in path or "*" in path:
                continue
            if not (ROOT / path).exists():
                bad.append(f"{where}: {path} does not exist")
        for m in SECTION.finditer(text):
            section = (m.group(1) or m.group(2)).strip()
            if not any(h.lower().startswith(section.lower()) for h in headings):
                bad.append(f"{where}: README.md has no section {section!r} (its sections: {sorted(headings)})")
    return bad


@pytest.mark.parametrize("prog", ["twip", "twip-fw", "twip-sim"])
def test_every_path_and_readme_section_a_help_names_exists(prog):
    parser = dict(_parsers())[prog]
    assert stale_references(_texts(parser, prog)) == []


def test_the_check_finds_a_gone_section_and_a_gone_file():
    got = stale_references(
        [
            ("x", "see the README's Performance section"),
            ("y", "docs/no-such-page.md and docs/usage.md"),
            ("z", "the README's Set-up section"),
        ]
    )
    assert len(got) == 2
    assert "Performance" in got[0] and "docs/no-such-page.md" in got[1]


def test_twip_help_groups_every_command_once():
    from tools.cli import GROUPS, build_parser

    p = build_parser()
    (sub,) = [a for a in p._actions if isinstance(a, argparse._SubParsersAction)]
    grouped = [n for _, names in GROUPS for n in names]
    assert sorted(grouped) == sorted(sub.choices) and len(grouped) == len(set(grouped))
    text = p.format_help()
    assert "other:" not in text
    assert all(f"  {title}:" in text for title, _ in GROUPS)


def test_check_takes_config_and_keeps_the_positional(capsys):
    from tools import cli

    example = str(ROOT / "examples" / "table2-odrive-0.6.toml")
    assert cli.main(["check", "--config", example]) == 0
    by_option = capsys.readouterr().out
    assert cli.main(["check", example]) == 0
    assert capsys.readouterr().out == by_option and by_option.startswith(f"{example}: ok")
    assert cli.main(["check"]) == 2
    assert "twip check --config FILE" in capsys.readouterr().err


@pytest.mark.parametrize("prog", ["twip", "twip-fw", "twip-sim"])
def test_no_help_text_shows_rst_markup(prog):
    parser = dict(_parsers())[prog]
    marked = [
        f"{where}: {text[:60]}" for where, text in _texts(parser, prog) if re.search(r"``|:(mod|func|class):`", text)
    ]
    assert marked == []
