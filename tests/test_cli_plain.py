"""``twip`` on the robot's install (``pip install .``, no extras): the parser and the robot's commands
import no optional library, and a command that needs one names its extra.

The plain install is played in a subprocess of this (full) venv with the optional libraries made
unimportable (``sys.modules[name] = None``: ``import name`` raises ModuleNotFoundError, as where it
is not installed); ``make check-install`` does the same on a real plain install."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tools.extras import OPTIONAL, MissingExtra, missing_extra

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = str(ROOT / "examples" / "table2-odrive-0.6.toml")
#: what the plain install lacks (tools/extras.py), and the extras' other big ones
BLOCKED = sorted(set(OPTIONAL) | {"sympy", "hypothesis"})

PLAIN = """
import contextlib, io, json, sys
for name in {blocked!r}:
    sys.modules[name] = None
from tools import cli
cli.build_parser()
loaded = sorted(m for m in sys.modules if sys.modules[m] is not None and m.split(".")[0] in {blocked!r})
out = {{"loaded": loaded, "runs": []}}
for argv in {runs!r}:
    o, e = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(o), contextlib.redirect_stderr(e):
        try:
            rc = cli.main(argv)
        except SystemExit as x:
            rc = x.code
    out["runs"].append({{"argv": argv, "rc": rc, "out": o.getvalue(), "err": e.getvalue()}})
print(json.dumps(out))
"""


def plain(*runs) -> dict:
    """``twip`` with each argv of ``runs`` in one subprocess without the optional libraries."""
    code = PLAIN.format(blocked=BLOCKED, runs=[list(r) for r in runs])
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    return json.loads(r.stdout)


def test_the_robots_commands_run_without_the_optional_libraries():
    got = plain(
        ["--help"],
        ["check", EXAMPLE],
        ["doctor", "--help"],
        ["bringup", "--help"],
        ["gains", "--help"],
        ["gains"],
        ["tune", "--help"],
        ["tune", "--config", EXAMPLE, "--interface", "virtual", "--channel", "twip-plain", "get", "kp_vel_nms_per_m"],
    )
    assert got["loaded"] == []
    runs = {" ".join(r["argv"][:1] + [a for a in r["argv"][1:] if a.startswith("-")]): r for r in got["runs"]}
    top = runs["--help"]
    assert top["rc"] == 0 and "doctor" in top["out"] and "bringup" in top["out"], top
    check = runs["check"]
    assert check["rc"] == 0 and check["out"].startswith(f"{EXAMPLE}: ok"), check
    assert check["err"] == "", check  # no warning about the plant's numba: a check runs no plant
    for cmd in ("doctor", "bringup"):
        h = runs[f"{cmd} --help"]
        assert h["rc"] == 0 and "--interface" in h["out"] and "--channel" in h["out"], h
    assert runs["gains --help"]["rc"] == 0
    gains = runs["gains"]
    assert gains["rc"] == 2 and gains["out"] == ""
    assert gains["err"] == "twip gains: error: needs python-control: pip install 'twip[tools]'\n"
    assert runs["tune --help"]["rc"] == 0 and "--interface" in runs["tune --help"]["out"]
    tune = runs["tune --config --interface --channel"]  # the client and the robot file, no firmware there
    assert tune["rc"] == 3 and "no FwParams from the firmware" in tune["err"], tune


def test_a_robot_file_that_designs_by_lqr_names_the_extra_on_the_plain_install(tmp_path):
    f = tmp_path / "lqr.toml"
    f.write_text('[controller]\ndesign = "lqr"\n')
    (run,) = plain(["check", str(f)])["runs"]
    assert run["rc"] == 2 and run["out"] == ""
    lines = run["err"].splitlines()
    assert len(lines) == 1 and "controller.design" in lines[0] and "twip[tools]" in lines[0], run["err"]


#: what building the parser does not import either (the plain install's heavier libraries: together
#: 0.1-0.2 s of a twip --help of 0.3 s on the build machine)
NOT_FOR_THE_PARSER = ("numpy", "can", "cantools")


def test_building_the_parser_loads_no_optional_library_nor_numpy_or_python_can():
    """In the full install too: ``twip --help`` pays for neither python-control, numba nor numpy,
    python-can or cantools (each command imports them when it runs)."""
    names = (*BLOCKED, *NOT_FOR_THE_PARSER)
    code = (
        "import sys, tools.cli; tools.cli.build_parser(); "
        f"print(sorted({{m.split('.')[0] for m in sys.modules}} & set({names!r})))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"


# --------------------------------------------------------------------------------------------------
# the table of extras


def _pyproject() -> dict:
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _extra_dists(extras: dict, name: str) -> set:
    """The distributions an extra brings, through ``twip[...]`` included ones."""
    out = set()
    for req in extras[name]:
        head = req.split(";")[0].strip()
        if head.startswith("twip["):
            for inner in head[len("twip[") : head.index("]")].split(","):
                out |= _extra_dists(extras, inner.strip())
            continue
        dist = head
        for sep in ("[", ">", "<", "=", "!", "~", " "):
            dist = dist.split(sep)[0]
        out.add(dist.lower())
    return out


@pytest.mark.parametrize("module", sorted(OPTIONAL))
def test_each_optional_module_is_in_the_extra_the_table_names(module):
    project = _pyproject()["project"]
    extras = project["optional-dependencies"]
    base = {d.split(";")[0].split(">")[0].split("[")[0].strip().lower() for d in project["dependencies"]}
    _label, dist, extra = OPTIONAL[module]
    assert dist in _extra_dists(extras, extra), f"{module}: {dist} is not in the {extra} extra"
    assert dist not in base, f"{dist} is a dependency of the plain install, not an extra's"


def test_a_missing_optional_module_becomes_the_line_naming_its_extra():
    err = missing_extra(ModuleNotFoundError("No module named 'control'", name="control"))
    assert isinstance(err, MissingExtra) and isinstance(err, ImportError)
    assert str(err) == "needs python-control: pip install 'twip[tools]'"
    assert str(missing_extra(ModuleNotFoundError("x", name="numba.core"))) == "needs numba: pip install 'twip[sim]'"
    assert missing_extra(ModuleNotFoundError("x", name="hal.nothing")) is None  # a bug, not an extra
    assert missing_extra(ImportError("x")) is None


def test_the_parsers_choices_are_the_libraries():
    """The choices the parser holds itself (their modules import numba or numpy)."""
    from firmware_py.design import METHODS
    from sim_bus.world import WORLDS
    from tools.cli.gains import METHODS as PARSER_METHODS
    from tools.cli.options import WORLDS as PARSER_WORLDS

    assert PARSER_WORLDS == WORLDS
    assert PARSER_METHODS == METHODS
