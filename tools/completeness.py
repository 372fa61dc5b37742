"""Is a run's bus record complete? The log against the nodes' own word (docs/record.md).

Three independent counts meet here:

* what each node says it sent, per arbitration ID (``tx_frames`` in ``twip-fw``'s status line and
  in ``twip-sim``'s ``{"sim": ...}`` line: every frame python-can accepted, counted by
  :class:`hal.bus.NodeBus`);
* what the recorder holds, per ID (:class:`tools.buslog.BusLogger`'s summary), and what the
  kernel says it dropped from the recorder's socket (``SO_MEMINFO`` drops);
* the per-tick counters inside the frames: every tick of the run must have its truth frames and
  its motor commands (``record_from_log``'s ``missing``), where no fault was injected to withhold
  them.

A record is complete when, for every ID, frames logged = frames sent, the kernel dropped nothing,
and (without injected faults) no tick lacks a frame. Anything else is a failed run: the metrics
of a record that may be incomplete are not reported.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Iterable, Mapping

__all__ = ["Completeness", "check", "message_names"]


def message_names(db=None) -> dict[int, str]:
    """Arbitration ID -> DBC message name."""
    if db is None:
        from hal.dbc import load_database

        db = load_database()
    return {m.frame_id: m.name for m in db.messages}


def _ids(counts: Mapping[str, int] | None) -> dict[int, int]:
    return {int(k, 16) if isinstance(k, str) else int(k): int(v) for k, v in (counts or {}).items()}


@dataclass
class Completeness:
    complete: bool | None  # None: a node reported no counters, so the record cannot be checked
    logged: int
    sent: dict[str, int | None]  # per node: frames it says it sent (None: no report)
    lost: dict[str, int] = field(default_factory=dict)  # message: sent by a node, not in the log
    extra: dict[str, int] = field(default_factory=dict)  # message: in the log, sent by no node
    #: frames of IDs declared foreign (another sender the run expects: cangen, another ECU), per ID
    foreign: dict[str, int] = field(default_factory=dict)
    kernel_drops: int | None = None
    tick_gaps: dict[str, int] = field(default_factory=dict)  # message: ticks without it
    unverified: list[str] = field(default_factory=list)

    @property
    def lost_frames(self) -> int:
        return sum(self.lost.values())

    def message(self) -> str:
        """One line: 'complete: ...' or what is wrong, naming the messages."""

        def top(d: dict, n: int = 6) -> str:
            items = sorted(d.items(), key=lambda kv: -kv[1])
            return ", ".join(f"{k} {v}" for k, v in items[:n]) + (", ..." if len(items) > n else "")

        sent = {k: v for k, v in self.sent.items() if v is not None}
        total = sum(sent.values())
        if self.complete:
            by = " + ".join(f"{k} {v}" for k, v in sent.items())
            nf = sum(self.foreign.values())
            also = f" + {nf} foreign ({top(self.foreign)})" if nf else ""
            return f"complete: {self.logged} frames logged = {total} sent ({by}){also}; kernel drops " + (
                f"{self.kernel_drops}" if self.kernel_drops is not None else "n/a"
            )
        parts = []
        if self.lost:
            pct = 100.0 * self.lost_frames / total if total else 0.0
            parts.append(
                f"{self.lost_frames} of {total} frames sent are not in the log ({pct:.1f} %): {top(self.lost)}"
            )
        if self.kernel_drops:
            parts.append(
                f"the kernel dropped {self.kernel_drops} frames from the recorder's socket (receive buffer full)"
            )
        if self.extra:
            parts.append(
                f"{sum(self.extra.values())} frames in the log that no node of this run sent "
                f"({top(self.extra)}): another sender on the bus"
            )
        if self.tick_gaps:
            parts.append(f"ticks without their frames: {top(self.tick_gaps)}")
        if self.unverified:
            parts.append(f"cannot be checked: {', '.join(self.unverified)} reported no transmit counters")
        return "record incomplete: " + "; ".join(parts)

    def as_dict(self) -> dict:
        d = asdict(self)
        d["lost_frames"] = self.lost_frames
        d["message"] = self.message()
        return d


def check(
    logged_per_id: Mapping[str, int],
    sent_by: Mapping[str, Mapping[str, int] | None],
    kernel_drops: int | None = None,
    tick_gaps: Mapping[str, int] | None = None,
    names: Mapping[int, str] | None = None,
    foreign_ids: Iterable[int] = (),
) -> Completeness:
    """Compare a record with the nodes' transmit counters.

    ``logged_per_id``: the recorder's frames per ID (hex string or int keys); ``sent_by``: node name
    -> its ``tx_frames`` (None: the node printed none, e.g. it was killed); ``tick_gaps``: message ->
    ticks without it (only where no fault withheld frames). With a node unverified, only the IDs of
    the nodes that reported are checked, and frames of other IDs are not called extra.
    ``foreign_ids``: IDs another sender is expected to put on the bus (a flood from ``cangen``,
    another device): their frames are counted in ``foreign``, not called extra.
    """
    names = dict(names) if names is not None else message_names()
    logged = _ids(logged_per_id)
    fids = {int(i) for i in foreign_ids}
    sent: dict[int, int] = {}
    unverified = []
    for node, counts in sent_by.items():
        if counts is None:
            unverified.append(node)
            continue
        for i, n in _ids(counts).items():
            sent[i] = sent.get(i, 0) + n
    name = lambda i: names.get(i, f"0x{i:X}")  # noqa: E731
    # a foreign ID's frames beyond what the nodes sent are the other sender's (cansend, cangen)
    foreign = {f"0x{i:X}": logged[i] - sent.get(i, 0) for i in sorted(fids) if logged.get(i, 0) > sent.get(i, 0)}
    for k, n in foreign.items():
        logged[int(k, 16)] -= n
    lost = {name(i): n - logged.get(i, 0) for i, n in sorted(sent.items()) if n > logged.get(i, 0)}
    extra = {} if unverified else {name(i): n - sent.get(i, 0) for i, n in sorted(logged.items()) if n > sent.get(i, 0)}
    gaps = {k: int(v) for k, v in (tick_gaps or {}).items() if v}
    bad = bool(lost or extra or kernel_drops or gaps)
    complete = False if bad else (None if unverified else True)
    return Completeness(
        complete=complete,
        logged=sum(logged.values()) + sum(foreign.values()),
        sent={node: (None if c is None else sum(_ids(c).values())) for node, c in sent_by.items()},
        lost=lost,
        extra=extra,
        foreign=foreign,
        kernel_drops=kernel_drops,
        tick_gaps=gaps,
        unverified=unverified,
    )
