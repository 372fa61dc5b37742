"""``make test-vcan``: the socketcan tests on a real kernel CAN stack (vcan0), natively or in a VM.

Natively where ``vcan0`` is up, or can be brought up (root, a kernel with ``CONFIG_CAN_VCAN``:
``modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0``). Elsewhere (a kernel
without CAN, such as these build machines') it boots Debian's stock kernel under qemu with
virtme-ng, the host's file system shared read-only, brings vcan0 up inside and runs the same tests
there; their output comes back on the console, and the exit code is this command's.

What it needs in the VM case, installed when missing (root): Debian's ``qemu-system-x86``,
``linux-image-amd64``, ``busybox-static`` and ``can-utils``, and ``virtme-ng`` from PyPI into this
venv. Software emulation (``--disable-kvm``) unless ``TWIP_VCAN_KVM=1``: nested KVM hangs on some
hosts (nothing after "Probing EDD"). A VM that cannot start is a failure with its reason, never a
skip. The tests selected are those named ``socketcan`` (``-k socketcan``); a run in which one of
them is skipped for want of CAN fails too, since a skipped socketcan test proves nothing here.

Status (issue 13): this runs the two socketcan tests; the rest of that issue (the lockstep claims,
kill and fault tests, can-utils checks over vcan) is still to come, and CI does not call it yet.
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
APT = ("qemu-system-x86", "linux-image-amd64", "busybox-static", "can-utils")
SELECT = ("-k", "socketcan")
_RC = "TWIP_VCAN_RC="


def _run(cmd, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(cmd, text=True, **kw)


def _vcan_native() -> tuple[bool, str]:
    from hal.bus import vcan_available

    ok, why = vcan_available("vcan0")
    if ok:
        return True, why
    if os.geteuid() != 0 or not shutil.which("ip"):
        return False, why
    _run(["modprobe", "vcan"], capture_output=True)
    _run(["ip", "link", "add", "dev", "vcan0", "type", "vcan"], capture_output=True)
    _run(["ip", "link", "set", "up", "vcan0"], capture_output=True)
    return vcan_available("vcan0")


def _pytest_args(extra) -> list[str]:
    return ["-m", "pytest", "-q", "-p", "no:cacheprovider", "-rA", *SELECT, "tests/", *extra]


def _verdict(output: str, rc: int) -> int:
    """pytest's exit code, made a failure when no test ran or a socketcan test was skipped for
    want of CAN (a test that skips *because* vcan0 exists, checking the message for kernels without
    it, is fine)."""
    m = re.search(r"(\d+) passed", output)
    if rc == 0 and (not m or int(m.group(1)) == 0):
        print("twip test-vcan: error: no socketcan test ran", file=sys.stderr)
        return 1
    no_can = [ln for ln in output.splitlines() if ln.startswith("SKIPPED") and re.search(r"not available|no CAN", ln)]
    if rc == 0 and no_can:
        print(
            "twip test-vcan: error: socketcan tests skipped on a machine with vcan0:\n  " + "\n  ".join(no_can),
            file=sys.stderr,
        )
        return 1
    return rc


def _ensure_vm_tools(py: str) -> str:
    """The virtme-ng command (vng) and a kernel image, installing what is missing."""
    missing = [p for p in APT if _run(["dpkg", "-s", p], capture_output=True).returncode != 0]
    if missing:
        if os.geteuid() != 0:
            raise SystemExit(f"twip test-vcan: error: needs Debian packages {' '.join(missing)} (run as root)")
        print(f"twip test-vcan: installing {' '.join(missing)}", flush=True)
        env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
        _run(["apt-get", "update", "-qq"], env=env, check=False)
        r = _run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", *missing], env=env)
        if r.returncode:
            raise SystemExit(f"twip test-vcan: error: apt-get install {' '.join(missing)} failed ({r.returncode})")
    vng = Path(py).parent / "vng"
    if not vng.exists():
        print("twip test-vcan: installing virtme-ng", flush=True)
        if _run([py, "-m", "pip", "install", "--quiet", "virtme-ng"]).returncode:
            raise SystemExit("twip test-vcan: error: pip install virtme-ng failed")
    return str(vng)


def _kernel() -> str:
    images = sorted(glob.glob("/boot/vmlinuz-*"))
    if not images:
        raise SystemExit("twip test-vcan: error: no kernel image in /boot (apt-get install linux-image-amd64)")
    return images[-1]


def run_in_vm(py: str, extra, timeout_s: float) -> int:
    vng = _ensure_vm_tools(py)
    image = _kernel()
    kvm = os.environ.get("TWIP_VCAN_KVM") == "1"
    inner = (
        "modprobe vcan && ip link add dev vcan0 type vcan && ip link set up vcan0 && "
        f"cd {ROOT} && {py} {' '.join(_pytest_args(extra))}; echo {_RC}$?"
    )
    cmd = [vng, "--run", image, "--user", "root", "--cpus", "2", "--memory", "2G", "--exec", inner]
    if not kvm:
        cmd.insert(3, "--disable-kvm")
    print(
        f"twip test-vcan: booting {image} in a VM ({'KVM' if kvm else 'software emulation'}, "
        "about a minute), then the socketcan tests inside",
        flush=True,
    )
    env = {**os.environ, "PATH": f"{Path(py).parent}:{os.environ.get('PATH', '')}"}
    t0 = time.monotonic()
    try:
        r = _run(
            cmd, env=env, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, timeout=timeout_s
        )
    except subprocess.TimeoutExpired:
        print(f"twip test-vcan: error: the VM did not finish within {timeout_s:g} s", file=sys.stderr)
        return 1
    out = r.stdout or ""
    sys.stdout.write(out)
    m = re.search(rf"{_RC}(\d+)", out)
    if m is None:
        print(
            f"twip test-vcan: error: the VM ended (exit code {r.returncode}) without the tests' result", file=sys.stderr
        )
        return 1
    rc = _verdict(out, int(m.group(1)))
    print(
        f"twip test-vcan: in the VM ({'KVM' if kvm else 'software emulation'}), "
        f"{time.monotonic() - t0:.0f} s, exit code {rc}"
    )
    return rc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.vcan_tests", description=__doc__.split("\n\n")[0])
    p.add_argument("--vm", action="store_true", help="use the VM even where vcan0 could be used natively")
    p.add_argument("--timeout", type=float, default=1800.0, metavar="S", help="limit for the VM run (default 1800)")
    p.add_argument("pytest_args", nargs="*", help="further pytest arguments")
    args = p.parse_args(argv)
    py = sys.executable
    os.chdir(ROOT)
    if not args.vm:
        ok, why = _vcan_native()
        if ok:
            print("twip test-vcan: vcan0 is up here: the socketcan tests run natively", flush=True)
            r = _run([py, *_pytest_args(args.pytest_args)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
            sys.stdout.write(r.stdout)
            return _verdict(r.stdout, r.returncode)
        print(f"twip test-vcan: no vcan0 here ({why}): using a VM", flush=True)
    return run_in_vm(py, args.pytest_args, args.timeout)


if __name__ == "__main__":
    sys.exit(main())
