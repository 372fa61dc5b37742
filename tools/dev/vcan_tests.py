"""``make test-vcan``: the socketcan tests on a real kernel CAN stack (vcan0, vcan1), natively or
in a VM.

Natively where vcan0 and vcan1 are up, or can be brought up (root, a kernel with
``CONFIG_CAN_VCAN``: ``modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0``).
Elsewhere (a kernel without CAN, such as these build machines') it boots Debian's stock kernel
under qemu with virtme-ng: the host's file system shared read-only, and an ext4 image of the
checkout, its venv and the standard library mounted over the same paths (:func:`build_image`:
reading through 9p under emulation was the slowest part of every test). Inside it brings up the
vcan devices and a dummy network device (udp_multicast needs a multicast route), compiles the
plant once and runs the selected tests; their output is streamed back, each VM's whole console is
kept in ``.vm/test-vcan-N.log``, and the exit code is this command's.

What the VM case needs, installed when missing (root): Debian's ``qemu-system-x86``,
``linux-image-amd64``, ``kmod`` (modprobe, which the guest runs from this file system), ``busybox-static`` and
``can-utils``, and ``virtme-ng`` from PyPI into this
venv. KVM where a guest boots with it within 30 s, else software emulation (nested KVM hangs on
these hosts with nothing after "Probing EDD"); ``TWIP_VCAN_KVM=0|1`` forces one. A VM that cannot
start is a failure with its reason, never a skip; so is a run with no test or with any skipped
socketcan test (on a machine with vcan a skip proves nothing).

Which tests: pytest's marker ``socketcan`` (``--set all``, the default), or without the ``long``
ones (``--set ci``: what CI runs; the long ones take minutes each under emulation). ``--vms N``
splits them over N VMs, longest first (:data:`COSTS`). Further arguments go to pytest (node IDs
select tests; options such as ``-s`` pass through).
"""

from __future__ import annotations

import argparse
import glob
import os
import re
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
APT = ("qemu-system-x86", "linux-image-amd64", "kmod", "busybox-static", "can-utils")
#: the marker expression of each set: all socketcan tests, or CI's subset without the ``long`` ones
#: (whole climbs and standstills, the faults subset, the flood, real-time runs: a 22 s run takes 3
#: to 8 minutes in the emulated machine; all of them together well over an hour)
SETS = {"all": "socketcan", "ci": "socketcan and not long"}
#: the vcan devices the tests use (vcan1: the ENOBUFS test's rate-limited bus)
VCAN_DEVICES = ("vcan0", "vcan1")
_RC = "TWIP_VCAN_RC="


def _run(cmd, **kw) -> subprocess.CompletedProcess:
    """``subprocess.run``; a program that is not installed (a fresh machine has no ``modprobe``
    without kmod) is an exit code 127, as a shell gives, not an exception."""
    try:
        return subprocess.run(cmd, text=True, **kw)
    except FileNotFoundError as exc:
        return subprocess.CompletedProcess(cmd, 127, "", f"{cmd[0]}: not found ({exc.strerror})")


def _vcan_native() -> tuple[bool, str]:
    """vcan0 up here (and vcan1, which the ENOBUFS test shapes), bringing them up where root can."""
    from hal.bus import vcan_available

    ok, why = vcan_available("vcan0")
    if ok and all(vcan_available(d)[0] for d in VCAN_DEVICES):
        return True, why
    if os.geteuid() != 0 or not shutil.which("ip"):
        return ok, why
    _run(["modprobe", "vcan"], capture_output=True)
    for d in VCAN_DEVICES:
        _run(["ip", "link", "add", "dev", d, "type", "vcan"], capture_output=True)
        _run(["ip", "link", "set", "up", d], capture_output=True)
    return vcan_available("vcan0")


_SET = ["all"]


def _select() -> tuple[str, str]:
    return ("-m", SETS[_SET[0]])


def _where(extra) -> list[str]:
    """``tests/`` unless the extra arguments name tests or paths themselves."""
    return [] if any(not str(a).startswith("-") for a in extra) else ["tests/"]


def _options(extra) -> list[str]:
    """The options of ``extra`` without its selection (-k EXPR, -m EXPR and node IDs: the host
    collected with them, and the guest gets the node IDs in a file)."""
    out, skip = [], False
    for a in map(str, extra):
        if skip:
            skip = False
        elif a in ("-k", "-m"):
            skip = True
        elif a.startswith("-") and not a.startswith(("-k", "-m")):
            out.append(a)
    return out


def _pytest_args(extra, select: str | None = None) -> list[str]:
    """pytest's arguments: the socketcan marker and ``extra``, or ``select`` (an @file of node IDs).
    -v: one line per test as it ends (a CI log shows where a long VM run is); --durations: the cost."""
    which = [select, *_options(extra)] if select else [*_select(), *_where(extra), *extra]
    return ["-m", "pytest", "-v", "-p", "no:cacheprovider", "-rA", "--durations=0", *which]


def _verdict(output: str, rc: int) -> int:
    """pytest's exit code, made a failure when no test ran or any socketcan test was skipped
    (on a machine with vcan0 every one of them must run: a skip proves nothing). Prints the
    count."""
    tail = output[output.rfind("short test summary") :] if "short test summary" in output else output
    passed = sum(int(n) for n in re.findall(r"(\d+) passed", tail[-2000:]))
    skipped = [ln for ln in output.splitlines() if ln.startswith("SKIPPED")]
    failed = sum(int(n) for n in re.findall(r"(\d+) (?:failed|error)", tail[-2000:]))
    print(f"twip test-vcan: {passed} socketcan tests passed, {failed} failed, {len(skipped)} skipped")
    if rc == 0 and passed == 0:
        print("twip test-vcan: error: no socketcan test ran", file=sys.stderr)
        return 1
    if skipped:
        print(
            "twip test-vcan: error: socketcan tests skipped on a machine with vcan0:\n  " + "\n  ".join(skipped),
            file=sys.stderr,
        )
        return rc or 1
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


#: never put into the guest's image: the repository's history, earlier runs' output, caches
_SKIP_NAMES = {".git", ".vm", "runs", "out", ".pytest_cache", ".hypothesis", ".ruff_cache"}


def _stage(src: Path, dst: Path, skip_rel: tuple[str, ...] = ()) -> int:
    """Mirror ``src`` into ``dst`` with hard links (a copy where linking fails); returns bytes."""
    total = 0
    for dirpath, dirnames, filenames in os.walk(src):
        here = Path(dirpath)
        rel = here.relative_to(src)
        (dst / rel).mkdir(parents=True, exist_ok=True)
        keep = []
        for d in dirnames:
            if d in _SKIP_NAMES or (rel / d).as_posix() in skip_rel:
                continue
            if (here / d).is_symlink():
                os.symlink(os.readlink(here / d), dst / rel / d)
                continue
            keep.append(d)
        dirnames[:] = keep
        for f in filenames:
            s, d = here / f, dst / rel / f
            if s.is_symlink():
                os.symlink(os.readlink(s), d)
                continue
            try:
                os.link(s, d)
            except OSError:
                shutil.copy2(s, d)
            total += s.stat().st_size
    return total


def build_image(py: str, out_dir: Path, extra_files: dict[str, str] | None = None) -> tuple[Path, dict[str, str]]:
    """An ext4 image of what the tests read: the checkout (with its venv) and the interpreter's
    standard library. The guest mounts it over the same paths, so every file Python opens comes
    from a block device through the guest's page cache instead of the read-only 9p share, which
    under software emulation reads at about a megabyte a second (numba's llvmlite alone is 170 MB:
    a simulator start took 50 s over 9p). ``extra_files``: {path inside the image: text} (the
    shards' test lists). Returns (image, {guest path: path inside the image})."""
    import sysconfig

    stdlib = Path(sysconfig.get_paths()["stdlib"]).resolve()
    stage = out_dir / "stage"
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    total = _stage(ROOT, stage / "checkout")
    mounts = {str(ROOT): "checkout"}
    if not stdlib.is_relative_to(ROOT):
        # the interpreter's own site-packages (the venv does not use it) and its test suite stay out
        total += _stage(stdlib, stage / "stdlib", ("site-packages", "dist-packages", "test"))
        mounts[str(stdlib)] = "stdlib"
    for rel, text in (extra_files or {}).items():
        (stage / rel).parent.mkdir(parents=True, exist_ok=True)
        (stage / rel).write_text(text)
    image = out_dir / "twip-vm.ext4"
    if image.exists():
        image.unlink()
    size_kib = int(total * 1.25 / 1024) + 256 * 1024
    r = _run(
        [
            "mke2fs",
            "-q",
            "-t",
            "ext4",
            "-O",
            "^has_journal",
            "-L",
            "twip",
            "-d",
            str(stage),
            str(image),
            f"{size_kib}k",
        ],
        capture_output=True,
    )
    shutil.rmtree(stage, ignore_errors=True)
    if r.returncode:
        raise SystemExit(f"twip test-vcan: error: mke2fs of the guest image failed: {r.stderr.strip()}")
    return image, mounts


def _mount_script(mounts: dict[str, str]) -> str:
    """Guest shell: mount the image (the first virtio disk, read-only) and bind its trees over
    their paths."""
    lines = [
        "(modprobe virtio_blk; modprobe ext4) 2>/dev/null",
        "for i in $(seq 1 50); do [ -b /dev/vda ] && break; sleep 0.2; done",
        "mkdir -p /run/twip-image && mount -t ext4 -o ro,noload /dev/vda /run/twip-image",
    ]
    lines += [f"mount --bind /run/twip-image/{sub} {guest}" for guest, sub in mounts.items()]
    return " && ".join(lines)


def _guest_net() -> str:
    """Guest shell: the vcan devices, and a network for udp_multicast (the guest has no NIC: a
    dummy device carries the multicast routes; it transmits nothing, the kernel loops the groups
    back locally as on the host)."""
    links = [f"ip link add dev {d} type vcan && ip link set up {d}" for d in VCAN_DEVICES]
    return " && ".join(
        [
            "modprobe vcan",
            *links,
            "ip link set lo up",
            "modprobe dummy && ip link add twip0 type dummy && ip link set twip0 multicast on up",
            "ip addr add 10.254.0.1/24 dev twip0 && ip route add 224.0.0.0/4 dev twip0",
        ]
    )


def _vng_cmd(vng: str, kernel: str, inner: str, kvm: bool, image: Path | None) -> list[str]:
    cmd = [vng, "--run", kernel, "--user", "root", "--cpus", "2", "--memory", "4G"]
    if not kvm:
        cmd.append("--disable-kvm")
    if image is not None:
        cmd.append(f"--qemu-opts=-drive file={image},format=raw,if=virtio,readonly=on")
    return [*cmd, "--exec", inner]


def _kvm_boots(vng: str, kernel: str, env: dict, timeout_s: float = 30.0) -> tuple[bool, str]:
    """Whether a VM boots with KVM here: /dev/kvm usable and a trivial guest answers in time
    (nested KVM hangs on some hosts with nothing after "Probing EDD")."""
    if os.environ.get("TWIP_VCAN_KVM") == "0":
        return False, "TWIP_VCAN_KVM=0"
    if not os.access("/dev/kvm", os.R_OK | os.W_OK):
        return False, "no usable /dev/kvm"
    p = subprocess.Popen(
        _vng_cmd(vng, kernel, "echo TWIP_KVM_OK", True, None),
        env=env,
        stdin=subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,  # vng starts qemu as its child: the whole group goes on timeout
    )
    try:
        out, _ = p.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        _kill_group(p)
        return False, f"a KVM guest did not boot within {timeout_s:g} s (nested KVM hangs on some hosts)"
    if "TWIP_KVM_OK" in (out or ""):
        return True, "KVM boots"
    return False, f"a KVM guest failed (exit code {p.returncode})"


def _kill_group(p: subprocess.Popen) -> None:
    """SIGKILL a process started with ``start_new_session`` and everything it started."""
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait()


#: relative cost of the socketcan tests in the emulated machine (measured: minutes per unit, about),
#: for splitting them over VMs; a test not named here counts 1
COSTS = {
    "test_climb_over_bus": 10,
    "test_standstill_over_bus": 10,
    "test_cangen_flood": 5,
    "test_two_lockstep_runs": 4,
    "test_lockstep_speed_over_vcan": 4,
    "test_candump_records": 3,
    "test_cansend": 2.5,
    "test_a_subset_of_twip_faults": 2.5,
    "test_canbusload": 2,
    "test_killing": 1.5,
    "test_log_of_a_killed_run": 1.5,
}


def _collect(py: str, extra) -> list[str]:
    """The node IDs of the socketcan tests (collected here: collection needs no CAN)."""
    r = _run(
        [py, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", *_select(), *_where(extra), *extra],
        capture_output=True,
    )
    ids = [ln.strip() for ln in r.stdout.splitlines() if "::" in ln and not ln.startswith(" ")]
    if r.returncode not in (0,) or not ids:
        raise SystemExit(f"twip test-vcan: error: collecting the socketcan tests failed:\n{r.stdout[-2000:]}{r.stderr}")
    return ids


def _split(ids: list[str], n: int) -> list[list[str]]:
    """Longest first onto the least loaded shard (each keeps the tests' own order)."""
    cost = {i: next((c for k, c in COSTS.items() if k in i), 1.0) for i in ids}
    shards: list[list[str]] = [[] for _ in range(n)]
    load = [0.0] * n
    for i in sorted(ids, key=lambda i: -cost[i]):
        j = load.index(min(load))
        shards[j].append(i)
        load[j] += cost[i]
    order = {i: k for k, i in enumerate(ids)}
    return [sorted(sh, key=order.get) for sh in shards if sh]


class _Guest:
    """One VM running one shard; its console streamed to stdout (prefixed) and to a log file."""

    def __init__(self, name: str, cmd: list[str], env: dict, log_path: Path, prefix: str) -> None:
        self.name, self.log_path, self.prefix = name, log_path, prefix
        self.lines: list[str] = []
        self.log = open(log_path, "w")
        self.proc = subprocess.Popen(
            cmd,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            start_new_session=True,  # vng starts qemu as its child: stopped as a group
        )
        self.thread = threading.Thread(target=self._pump, daemon=True)
        self.thread.start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.append(line)
            self.log.write(line)
            self.log.flush()
            if not line.startswith("[ "):  # kernel messages go to the log only
                sys.stdout.write(self.prefix + line)
                sys.stdout.flush()
        self.proc.wait()

    def kill(self) -> None:
        if self.proc.poll() is None:
            _kill_group(self.proc)

    def close(self) -> None:
        self.thread.join(5)
        self.log.close()


def run_in_vm(py: str, extra, timeout_s: float, shards: int = 2) -> int:
    vng = _ensure_vm_tools(py)
    kernel = _kernel()
    env = {**os.environ, "PATH": f"{Path(py).parent}:{os.environ.get('PATH', '')}"}
    if os.environ.get("TWIP_VCAN_KVM") == "1":
        kvm, why = True, "TWIP_VCAN_KVM=1"
    else:
        kvm, why = _kvm_boots(vng, kernel, env)
    accel = "KVM" if kvm else f"software emulation (TCG: {why})"
    work = ROOT / ".vm"
    work.mkdir(exist_ok=True)
    t0 = time.monotonic()
    ids = _collect(py, extra)
    parts = _split(ids, max(1, shards))
    files = {f"shards/{k}.args": "".join(f"{i}\n" for i in part) for k, part in enumerate(parts)}
    image, mounts = build_image(py, work, files)
    print(
        f"twip test-vcan: {len(ids)} socketcan tests in {len(parts)} VM(s) ({', '.join(str(len(p)) for p in parts)});"
        f" guest image {image.name} ({image.stat().st_size >> 20} MiB: the checkout, its venv and the standard "
        f"library) in {time.monotonic() - t0:.0f} s",
        flush=True,
    )
    print(f"twip test-vcan: booting {kernel}, {accel}; then the socketcan tests inside", flush=True)
    guests = []
    for k in range(len(parts)):
        inner = " && ".join(
            [
                _mount_script(mounts),
                _guest_net(),
                f"cd {ROOT}",
                # numba compiles the plant for the emulated CPU once per boot (its cache is keyed to
                # the CPU): here, before the tests, rather than inside the first test's start-up wait
                f"{{ t0=$(date +%s); {py} -c 'import sim_bus.kernel'; echo twip test-vcan: plant compiled in the"
                " guest in $(( $(date +%s) - t0 )) s; }",
                f"PYTHONUNBUFFERED=1 {py} {shlex.join(_pytest_args(extra, f'@/run/twip-image/shards/{k}.args'))};"
                f" echo {_RC}$?",
            ]
        )
        guests.append(
            _Guest(f"vm{k}", _vng_cmd(vng, kernel, inner, kvm, image), env, work / f"test-vcan-{k}.log", f"[vm{k}] ")
        )
    deadline = time.monotonic() + timeout_s
    try:
        for g in guests:
            g.thread.join(max(0.0, deadline - time.monotonic()))
    finally:
        for g in guests:
            g.kill()
            g.close()
    wall = time.monotonic() - t0
    rc = 0
    for g in guests:
        out = "".join(g.lines)
        m = re.search(rf"{_RC}(\d+)", out)
        if m is None:
            why = f"did not finish within {timeout_s:g} s" if wall >= timeout_s else "ended"
            print(
                f"twip test-vcan: error: {g.name} {why} without the tests' result; console: {g.log_path}",
                file=sys.stderr,
            )
            rc = rc or 1
            continue
        print(f"twip test-vcan: {g.name}: ", end="")
        rc = rc or _verdict(out, int(m.group(1)))
    print(
        f"twip test-vcan: {len(ids)} socketcan tests in {len(parts)} VM(s) ({accel}), {wall:.0f} s, exit code {rc}; "
        f"consoles in {work}/test-vcan-*.log"
    )
    return rc


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.dev.vcan_tests", description=__doc__.split("\n\n")[0])
    p.add_argument("--vm", action="store_true", help="use the VM even where vcan0 could be used natively")
    p.add_argument("--timeout", type=float, default=3000.0, metavar="S", help="limit for the VM run (default 3000)")
    p.add_argument(
        "--vms",
        type=int,
        default=int(os.environ.get("TWIP_VCAN_VMS") or 1),
        metavar="N",
        help="VMs to split the tests over (default 1, or TWIP_VCAN_VMS; two on a 2-core host ran each "
        "about 2.7 times slower than one alone)",
    )
    p.add_argument(
        "--set",
        choices=sorted(SETS),
        default=os.environ.get("TWIP_VCAN_SET") or "all",
        help="all socketcan tests (default), or ci: without the long ones (marker long); "
        "TWIP_VCAN_SET sets the default",
    )
    p.add_argument("pytest_args", nargs="*", help="further pytest arguments")
    args = p.parse_args(argv)
    _SET[0] = args.set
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
    return run_in_vm(py, args.pytest_args, args.timeout, args.vms)


if __name__ == "__main__":
    sys.exit(main())
