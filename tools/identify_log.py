"""Bus logs for identification: the sensor and command frames of a run as :class:`tools.identify.Samples`.

:func:`read_log` reads a log (any format ``can.LogReader`` reads: the candump/BLF of ``twip run`` or
``twip bringup --identify``, or a robot's own record), decodes it offline with cantools
(``hal.dbc.load_database``), and builds one row per control tick from the frames the firmware reads:
``ImuMotion`` (pitch, pitch rate, 8-bit tick), ``ImuAccel`` (specific force; the tick of the last
Sync), ``MotorFb_R/L`` (int24 position, unwrapped; 8-bit tick) and ``MotorCmd_R/L`` (torque command,
16-bit tick). Tags are widened to the last ``Sync_Tick`` as in ``tools.logparse``.

Refused with one line (:class:`tools.identify.IdentifyError`): a file python-can cannot read or that
ends inside a frame; a log without the frames of this robot's drives and IMU (another robot's node
IDs); ticks missing in the middle (a cut or lossy log); a run directory whose ``info.json`` says the
record is incomplete, or that has no ``info.json`` but a ``PARTIAL`` marker (an interrupted run).

:func:`write_log` writes simulated samples as such a log (candump format), for tests and for
recording in simulation without the bus.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from .identify import IdentifyError, Samples

__all__ = ["read_log", "write_log", "NEEDED"]

#: the messages a log must hold (tick-tagged ones every tick)
NEEDED = ("Sync", "MotorCmd_R", "MotorCmd_L", "MotorFb_R", "MotorFb_L", "ImuMotion")


def _widen(low: int, bits: int, ref: int | None) -> int:
    if ref is None:
        return int(low)
    m = 1 << bits
    return ref + ((int(low) - ref + m // 2) % m) - m // 2


def _record_verdict(path: Path) -> None:
    """Refuse a log whose run directory says the record is incomplete or the run was interrupted."""
    d = path.parent
    info = d / "info.json"
    if info.exists():
        try:
            doc = json.loads(info.read_text())
        except (OSError, ValueError):
            raise IdentifyError(f"{path}: its run's info.json is unreadable: the record cannot be checked") from None
        rec = doc.get("record") if isinstance(doc, dict) else None
        if isinstance(rec, dict) and rec.get("complete") is not True:
            why = rec.get("message") or "frames lost"
            raise IdentifyError(f"{path}: the run's record is incomplete ({why}): refit from a complete run")
    elif (d / "PARTIAL").exists():
        raise IdentifyError(f"{path}: the run was interrupted (PARTIAL, no info.json): its log ends mid-run")


def read_log(path: os.PathLike | str, counts_per_rev: int = 16384, wheels_up: bool | None = None, db=None) -> Samples:
    """The run in the log at ``path`` as Samples (see the module doc for what is refused).
    ``wheels_up``: None guesses it from the run (no pitch motion and wheels spinning: a stand)."""
    import can

    from hal.dbc import load_database

    p = Path(path)
    if not p.exists():
        raise IdentifyError(f"{p}: no such file")
    _record_verdict(p)
    db = db or load_database()
    names = NEEDED + ("ImuAccel",)
    by_id = {db.get_message_by_name(n).frame_id: (n, db.get_message_by_name(n)) for n in names}
    sync = None
    period_us = None
    pitch: dict[int, tuple] = {}
    fb_r: dict[int, int] = {}
    fb_l: dict[int, int] = {}
    cmd_r: dict[int, float] = {}
    cmd_l: dict[int, float] = {}
    acc: dict[int, float] = {}
    seen: dict[str, int] = {n: 0 for n in names}
    other_ids: dict[int, int] = {}
    frames = 0
    try:
        with can.LogReader(str(p)) as reader:
            for msg in reader:
                frames += 1
                if msg.is_error_frame or msg.is_remote_frame:
                    continue
                hit = by_id.get(msg.arbitration_id)
                if hit is None:
                    other_ids[msg.arbitration_id] = other_ids.get(msg.arbitration_id, 0) + 1
                    continue
                name, m = hit
                try:
                    d = m.decode(bytes(msg.data), decode_choices=False)
                except Exception:  # noqa: BLE001 - a short or corrupt frame: a cut log
                    raise IdentifyError(
                        f"{p}: frame {frames} ({name}) is cut short ({len(msg.data)} bytes): a truncated log"
                    ) from None
                seen[name] += 1
                if name == "Sync":
                    sync = int(d["Sync_Tick"])
                    if d["Sync_PeriodUs"]:
                        period_us = int(d["Sync_PeriodUs"])
                elif name == "ImuMotion":
                    k = _widen(d["ImuMotion_Tick"], 8, sync)
                    pitch[k] = (d["ImuMotion_Pitch"], d["ImuMotion_PitchRate"], d["ImuMotion_YawRate"])
                elif name in ("MotorFb_R", "MotorFb_L"):
                    k = _widen(d[f"{name}_Tick"], 8, sync)
                    (fb_r if name.endswith("R") else fb_l)[k] = int(d[f"{name}_Position"])
                elif name in ("MotorCmd_R", "MotorCmd_L"):
                    k = _widen(d[f"{name}_Tick"], 16, sync)
                    (cmd_r if name.endswith("R") else cmd_l).setdefault(k, float(d[f"{name}_TorqueCmd"]))
                elif name == "ImuAccel" and sync is not None:
                    acc[sync] = float(d["ImuAccel_AccX"])
    except IdentifyError:
        raise
    except Exception as exc:  # noqa: BLE001 - python-can's readers raise many types on a bad file
        raise IdentifyError(
            f"{p}: unreadable after frame {frames} ({type(exc).__name__}): a truncated log "
            "(it ends inside a frame) or not a bus log"
        ) from None
    if frames == 0:
        raise IdentifyError(f"{p}: no frames: an empty or truncated log")
    missing = [n for n in NEEDED if seen[n] == 0]
    if missing:
        others = ", ".join(f"0x{i:03X}" for i in sorted(other_ids, key=lambda i: -other_ids[i])[:5])
        hint = f" (it holds frames of IDs {others}: another robot's node IDs?)" if other_ids else ""
        raise IdentifyError(f"{p}: no {', '.join(missing)} frames of this robot (dbc/twip.dbc IDs){hint}")
    ticks = sorted(set(pitch) & set(fb_r) & set(fb_l))
    if len(ticks) < 10:
        raise IdentifyError(f"{p}: {len(ticks)} ticks with IMU and both encoders: not a run")
    k0, k1 = ticks[0], ticks[-1]
    n = k1 - k0 + 1
    have = np.zeros(n, dtype=bool)
    have[np.asarray(ticks) - k0] = True
    have &= np.isin(np.arange(k0, k1 + 1), np.fromiter(cmd_r, int)) & np.isin(
        np.arange(k0, k1 + 1), np.fromiter(cmd_l, int)
    )
    if not have.all():
        gaps = np.flatnonzero(~have)
        raise IdentifyError(
            f"{p}: {len(gaps)} of {n} ticks lack their IMU, encoder or command frames "
            f"(first at tick {k0 + int(gaps[0])}): a cut or lossy log"
        )
    dt = (period_us or 2000) * 1e-6
    ks = np.arange(k0, k1 + 1)
    two_pi = 2.0 * math.pi / counts_per_rev

    def unwrap(series: dict) -> np.ndarray:
        raw = np.array([series[k] for k in ks], dtype=np.int64)
        step = np.diff(raw)
        step = (step + (1 << 23)) % (1 << 24) - (1 << 23)
        return np.concatenate([[raw[0]], raw[0] + np.cumsum(step)]).astype(float) * two_pi

    pr = np.array([pitch[k][0] for k in ks])
    rate = np.array([pitch[k][1] for k in ks])
    yaw = np.array([pitch[k][2] for k in ks])
    ak = np.array(sorted(k for k in acc if k0 <= k <= k1), dtype=int)
    samples = Samples(
        dt,
        (ks - k0) * dt,
        pr,
        rate,
        unwrap(fb_r),
        unwrap(fb_l),
        np.array([cmd_r[k] for k in ks]),
        np.array([cmd_l[k] for k in ks]),
        ak - k0,
        np.array([acc[k] for k in ak]),
        False,
        yaw,
        str(p),
    )
    if wheels_up is None:
        spin = max(np.ptp(samples.enc_r_rad), np.ptp(samples.enc_l_rad))
        wheels_up = bool(np.std(pr) < 0.008 and spin > 5.0)
    samples.wheels_up = wheels_up
    return samples


def write_log(s: Samples, path: os.PathLike | str, counts_per_rev: int = 16384, db=None, first_tick: int = 0) -> Path:
    """Write ``s`` as a candump-format bus log of the frames :func:`read_log` reads (simulated runs)."""
    import can

    from hal.dbc import load_database

    db = db or load_database()
    m = {n: db.get_message_by_name(n) for n in NEEDED + ("ImuAccel",)}

    def enc(name: str, **sig) -> bytes:
        msg = m[name]
        full = {sg.name: 0 for sg in msg.signals}
        full.update(sig)
        return msg.encode(full, scaling=True, strict=False)

    acc_at = {int(k): float(a) for k, a in zip(s.acc_tick, s.acc_x_mps2)}
    p = Path(path)
    per = 2.0 * math.pi / counts_per_rev
    lim = (1 << 23) - 1
    with can.Logger(str(p)) as log:
        for i in range(s.n):
            k = first_tick + i
            t = float(s.t_s[i])

            def put(name: str, data: bytes, t=t) -> None:
                log.on_message_received(
                    can.Message(timestamp=t, arbitration_id=m[name].frame_id, data=data, is_extended_id=False)
                )

            put("Sync", enc("Sync", Sync_Tick=k, Sync_PeriodUs=int(round(s.dt_s * 1e6))))
            for side, e in (("R", s.enc_r_rad[i]), ("L", s.enc_l_rad[i])):
                c = int(math.floor(e / per))
                c = (c + lim + 1) % (1 << 24) - (lim + 1)
                put(
                    f"MotorFb_{side}",
                    enc(f"MotorFb_{side}", **{f"MotorFb_{side}_Position": c, f"MotorFb_{side}_Tick": k % 256}),
                )
            yaw = 0.0 if s.yaw_rate_rps is None else float(s.yaw_rate_rps[i])
            put(
                "ImuMotion",
                enc(
                    "ImuMotion",
                    ImuMotion_Pitch=float(s.pitch_rad[i]),
                    ImuMotion_PitchRate=float(s.pitch_rate_rps[i]),
                    ImuMotion_YawRate=yaw,
                    ImuMotion_Tick=k % 256,
                ),
            )
            if i in acc_at:
                put("ImuAccel", enc("ImuAccel", ImuAccel_AccX=acc_at[i]))
            for side, tq in (("R", s.tau_r_nm[i]), ("L", s.tau_l_nm[i])):
                put(
                    f"MotorCmd_{side}",
                    enc(
                        f"MotorCmd_{side}",
                        **{f"MotorCmd_{side}_TorqueCmd": float(tq), f"MotorCmd_{side}_Tick": k % 65536},
                    ),
                )
    return p
