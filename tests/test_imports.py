"""Layering: firmware_py and sim_bus never import each other, hal neither of them, and none of the
three imports tools; the control core imports no I/O."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
CORE = ("params", "model", "observer", "compensation", "pid", "controller", "estimator", "filters")
IO_LIBS = {
    "can",
    "cantools",
    "serial",
    "socket",
    "threading",
    "asyncio",
    "time",
    "os",
    "subprocess",
    "hal",
    "sim_bus",
    "tools",
}


def imports_of(path: Path) -> set:
    tree = ast.parse(path.read_text())
    out = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


@pytest.mark.parametrize(
    "pkg,forbidden",
    [
        ("firmware_py", "sim_bus"),
        ("sim_bus", "firmware_py"),
        ("hal", "sim_bus"),
        ("hal", "firmware_py"),
        # the layers point one way: tools (the CLI and its library) sits on all three
        ("firmware_py", "tools"),
        ("hal", "tools"),
        ("sim_bus", "tools"),
    ],
)
def test_packages_do_not_import_each_other(pkg, forbidden):
    files = list((ROOT / pkg).rglob("*.py"))
    assert files
    for f in files:
        assert forbidden not in imports_of(f), f"{f.relative_to(ROOT)} imports {forbidden}"


@pytest.mark.parametrize("mod", CORE)
def test_control_core_imports_no_io(mod):
    used = imports_of(ROOT / "firmware_py" / f"{mod}.py")
    assert not (used & IO_LIBS), f"firmware_py/{mod}.py imports {used & IO_LIBS}"


def test_the_firmware_process_loads_no_numba():
    """numba compiles the simulator's plant only: the firmware (what a robot runs) never loads it,
    nor the simulator."""
    import subprocess
    import sys

    code = (
        "import sys, firmware_py.main, firmware_py.loop, hal.bus, hal.devices; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('numba', 'llvmlite', 'sim_bus')))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "[]"
