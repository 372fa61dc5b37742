"""Every device is a registered profile: the drive profiles (hal.drives.REGISTRY, the simulator's
sim_bus.drives.REGISTRY) and the IMU profiles (hal.imus.REGISTRY) register the same way, each
supplies the whole interface, and no module outside a profile asks which profile it has."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from hal import drives as D
from hal import imus
from hal.codec import CodecSet
from sim_bus import drives as SD

ROOT = Path(__file__).resolve().parents[1]


def _members(proto) -> set[str]:
    names = set(getattr(proto, "__annotations__", {}))
    names |= {n for n, v in vars(proto).items() if callable(v) and not n.startswith("_")}
    return names


def _configs(profile: str):
    return D.drive_configs(profile, model=(D.drive_models(profile) or (None,))[0])


def test_both_sides_register_the_same_drive_profiles_twip_included():
    assert set(D.REGISTRY) == set(SD.REGISTRY) == set(D.PROFILES)
    assert "twip" in D.REGISTRY and D.DEFAULT_PROFILE == "twip"


@pytest.mark.parametrize("profile", D.PROFILES)
def test_every_drive_profile_supplies_the_whole_interface(profile):
    prof = D.get_profile(profile)
    missing = sorted(n for n in _members(D.DriveProfile) if not hasattr(prof, n))
    assert not missing, f"{profile} lacks {missing}"
    assert prof.name == profile
    configs = _configs(profile)
    codecs = CodecSet.from_dbc()
    for drive in D.make_drives(configs, codecs):
        missing = sorted(n for n in _members(D.Drive) if not hasattr(drive, n))
        assert not missing, f"{profile} drive lacks {missing}"
    nodes = SD.make_drive_nodes(configs, None if profile != "twip" else codecs, 0.1, {})
    for node in nodes:
        proto = SD.EmulatedDrive if node.twip_node is not None else SD.OwnDbcDrive
        missing = sorted(n for n in _members(SD.EmulatedDrive) | _members(proto) if not hasattr(node, n))
        assert not missing, f"{profile} emulated drive lacks {missing}"
        default, limit = node.error_field(node.side)
        assert 1 <= default <= limit


def test_every_imu_profile_registers_and_says_its_link():
    assert imus.DEFAULT_IMU == "twip"
    for name in imus.IMU_PROFILES:
        p = imus.imu_profile(name)
        assert p.name == name and isinstance(p.serial, bool)
    assert not imus.is_serial("twip") and imus.is_serial("witmotion")


#: what asking a device its profile looks like: a comparison with a profile name, a prefix test,
#: a guess by attribute, a type test against one profile's class
ASKS = re.compile(
    r"""(\.profile\s*[!=]=|profile\s*[!=]=\s*["']|\.profile\.startswith|imu\s*[!=]=\s*["']twip|"""
    r"""kind\s*==\s*["'](odrive|cubemars)|hasattr\(node,|isinstance\([^)]*(MotorDriverNode|ODriveAxisNode|AkMotorNode))"""
)
#: the profile modules themselves (they may know their own names)
PROFILE_MODULES = {
    "hal/twip_drive.py",
    "hal/odrive.py",
    "hal/cubemars.py",
    "hal/serial_imu.py",
    "sim_bus/odrive.py",
    "sim_bus/cubemars.py",
    "sim_bus/serial_imu.py",
}


def test_no_module_outside_a_profile_asks_which_profile_it_has():
    found = []
    for pkg in ("hal", "sim_bus", "tools", "firmware_py"):
        for f in sorted((ROOT / pkg).rglob("*.py")):
            rel = f.relative_to(ROOT).as_posix()
            if rel in PROFILE_MODULES:
                continue
            for n, line in enumerate(f.read_text().splitlines(), 1):
                if ASKS.search(line.split("#", 1)[0]):
                    found.append(f"{rel}:{n}: {line.strip()}")
    assert not found, "ask the profile (hal.drives.get_profile, hal.imus.imu_profile) instead:\n" + "\n".join(found)
