"""Fixtures shared by the test modules."""

import pytest

from hal.bus import open_buses


@pytest.fixture(autouse=True)
def no_leaked_buses():
    """Fail a test that leaves a bus opened by hal.bus.open_bus() running (and close it)."""
    before = set(map(id, open_buses()))
    yield
    leaked = [b for b in open_buses() if id(b) not in before]
    for b in leaked:
        b.shutdown()
    assert not leaked, f"test leaked open buses: {leaked}"


def run_twip(argv, capsys):
    """Run the ``twip`` command line in-process: (exit code, stdout)."""
    from tools import cli

    rc = cli.main(argv)
    return rc, capsys.readouterr().out
