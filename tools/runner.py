"""One run of a scenario and controller, in one process or over the bus: the runner that
``twip compare``, ``twip demo``, and the loops over runs call (:func:`make_runner`), and the lines
that report bus runs (their folders, their real-time figures)."""

from __future__ import annotations

import os

from hal.imus import DEFAULT_IMU

from .busopts import RT_MAX_MISSED
from .errors import UsageError

__all__ = ["BusRunner", "make_runner", "timing_hint", "pct_of_ticks", "runs_line"]


class BusRunner:
    """A bus run per controller (fresh udp channel each) via busrun.run_over_bus, each run's logs
    in its own directory under ``runs_dir``; ``records`` keeps each run's record verdict (a run
    whose record is incomplete raises RunError: no figures from it, docs/record.md)."""

    def __init__(
        self,
        bus: str,
        runs_dir="runs",
        drives=None,
        imu: str = DEFAULT_IMU,
        config=None,
        realtime: bool = False,
        jitter: str | None = None,
        fixed_dt: bool = False,
        world: str = "analytic",
    ) -> None:
        from .busrun import BusUnavailable, resolve_bus

        try:
            resolve_bus(bus)  # an unavailable transport is bad input (exit 2) before any run
        except BusUnavailable as e:
            raise UsageError(str(e)) from None
        self.bus = bus
        self.runs_dir = runs_dir
        self.drives = drives
        self.imu = imu
        self.config = config
        self.realtime = realtime
        self.jitter = jitter
        self.fixed_dt = fixed_dt
        self.world = world
        self.records: list[dict] = []
        self.statuses: list[dict] = []
        self.out_dirs: list[str] = []  # every run's folder, in order (listed at the end)
        self.mcap = False  # also write each run's MCAP (twip export) into its run directory
        self.mcaps: list[str] = []
        #: a plan (hal.plan.Plan) driving the runs (twip-sim --plan), and the scenario it was applied
        #: to (the simulator rebuilds that one by name)
        self.plan = None
        self.base_sc = None

    def __call__(self, sc, mode):
        from .busrun import default_out_dir, run_over_bus

        out_dir = default_out_dir(sc.name, mode, self.runs_dir)
        self.out_dirs.append(str(out_dir))
        rec, info = run_over_bus(
            self.base_sc if self.plan is not None else sc,
            mode,
            bus=self.bus,
            out_dir=out_dir,
            plan=self.plan,
            drives=self.drives,
            imu=self.imu,
            config=self.config,
            realtime=self.realtime,
            jitter=self.jitter,
            fixed_dt=self.fixed_dt,
            sim_args=("--world", self.world) if self.world != "analytic" else (),
            # real time: the firmware holds through a VM stall of up to 50 ms (as twip run --realtime)
            fw_args=("--max-missed", str(RT_MAX_MISSED)) if self.realtime else (),
        )
        self.records.append(info["record"])
        self.statuses.append(info.get("status") or {})
        if self.mcap:
            from .export import export_mcap

            self.mcaps.append(export_mcap(info["out_dir"]).path)
        return rec

    def timing_summary(self) -> str:
        """Real time: each run's loop figures, a line each, and what they mean (docs/realtime.md)."""
        from .legend import controller_name

        lines = ["real time, per run:"]
        for st in self.statuses:
            lat = st.get("lateness_us") or {}
            lines.append(
                f"  {controller_name(st.get('mode', '?'))}: ended in {st.get('state', '?')}, lateness p99/max "
                f"{lat.get('p99')}/{lat.get('max')} us, overruns {pct_of_ticks(st.get('overruns'), st.get('ticks'))}, "
                f"missed feedback {pct_of_ticks(st.get('missed_feedback'), st.get('ticks'))}, skipped ticks "
                f"{st.get('skipped_ticks')}"
            )
        lines.append(timing_hint())
        return "\n".join(lines)

    def summary(self, since: int = 0) -> str:
        """One line on the records of the runs since run ``since``."""
        rs = self.records[since:]
        logged = sum(r["logged"] for r in rs)
        drops = sum(r.get("kernel_drops") or 0 for r in rs)
        ok = sum(1 for r in rs if r["complete"])
        return (
            f"records: {ok} of {len(rs)} runs complete, {logged:,} frames logged = frames sent "
            f"(per message, against the nodes' counters), kernel drops {drops}"
        )


def timing_hint(max_missed: int = RT_MAX_MISSED) -> str:
    """What overruns, missed feedback and skipped ticks of a real-time run mean, and when they matter."""
    return (
        "  overruns: ticks whose work ran past the 2 ms period; missed feedback: ticks without a device's\n"
        "  answer in time (the last torques held); skipped: ticks let go to catch up. An idle machine with\n"
        "  real-time priority gives about 0; a busy or shared one tens to thousands, and the result drifts\n"
        "  from lockstep's (the same command without --realtime). The firmware faults after\n"
        f"  {max_missed} missed in a row here (5 on a robot: --max-missed); docs/realtime.md"
    )


def pct_of_ticks(n, ticks) -> str:
    """``n`` and its share of ``ticks`` (" (1.2 % of ticks)"), for the real-time counters."""
    if not n or not ticks:
        return f"{n}"
    return f"{n} ({100.0 * n / ticks:.1f} % of ticks)"


def _size_mb(d: str) -> float:
    total = 0
    for root, _, files in os.walk(d):
        for f in files:
            try:
                total += os.path.getsize(os.path.join(root, f))
            except OSError:
                pass
    return total / 1e6


def runs_line(out_dirs) -> str:
    """Where a command's run folders went, and the disk they take."""
    if not out_dirs:
        return ""
    parents = sorted({os.path.dirname(d) or "." for d in out_dirs})
    names = [os.path.basename(d) for d in out_dirs]
    listed = ", ".join(names) if len(names) <= 3 else f"{names[0]} ... {names[-1]}"
    mb = sum(_size_mb(d) for d in out_dirs)
    return (
        f"run folders: {len(names)} in {', '.join(p + '/' for p in parents)} ({listed}), {mb:.0f} MB "
        "on disk (make clean removes runs/ and out/)"
    )


def make_runner(
    bus: str, runs_dir="runs", drives=None, imu: str = DEFAULT_IMU, checked=None, timing=None, world: str = "analytic"
):
    """inprocess.run, or a :class:`BusRunner`; ``checked``: a robot file (tools.robotfile.check);
    ``world``: the simulator's physics (sim_bus.world.WORLDS)."""
    if checked is not None:
        drives = checked.rf.drives
        imu = checked.rf.imu.profile
    timing = timing or {}
    if bus == "inprocess":
        from . import inprocess

        if any(timing.values()):
            raise UsageError(
                "--realtime/--lockstep-jitter/--fixed-dt: the timing of a bus run; choose --bus udp or socketcan"
            )
        from hal.drives import profile_args

        if (drives is not None and profile_args(drives)) or imu != DEFAULT_IMU:
            raise UsageError("--drives/--imu: a device profile is a bus protocol; choose --bus udp or socketcan")
        if checked is not None:
            fw = checked.fw
            return lambda sc, mode: inprocess.run(
                sc, mode, params=fw.controller, robot=fw.robot, plant_params=checked.plant, world=world
            )
        if world != "analytic":
            return lambda sc, mode: inprocess.run(sc, mode, world=world)
        return inprocess.run
    return BusRunner(
        bus, runs_dir, drives, imu, config=None if checked is None else checked.path, world=world, **timing
    )
