"""twip-fw's end-of-run output: the summary for a person by default, the JSON status with --json
(what twip run, twip compare and twip soak read), the counters named for what they mean."""

from __future__ import annotations

from firmware_py.main import build_parser
from firmware_py.summary import format_summary, kernel_dropped_text, one_line

STATUS = {
    "ticks": 11000,
    "rate_hz": 500,
    "clock": "lockstep",
    "state": "BALANCING",
    "fault": "none",
    "mode": "ndob-pitchref",
    "overruns": 0,
    "skipped_ticks": 0,
    "missed_feedback": 0,
    "lateness_us": {"p50": 0.0, "p99": 0.0, "max": 0.0},
    "compute_us": {"p50": 50.0, "p99": 1143.0},
    "tx_frames": {"0x10": 11000, "0x6E": 10993},
    "e2e": {"drv_r": {"updates": 11000, "rejected": 0}, "imu": {"updates": 11000, "rejected": 2}},
    "kernel_filter": "bpf: 30 IDs dropped in the kernel (55 instructions)",
    "rx_dropped_in_kernel": 92470,
    "rx_dropped_in_kernel_counts": "filtered+overflow",
    "plausibility": {"imu_jumps": 0},
    "ride_through": {"gaps": 0},
    "rtf": 3.77,
}


def test_the_summary_says_state_and_fault_in_words_and_names_the_channel():
    text = format_summary(STATUS, "udp_multicast 239.74.38.38 port 43838")
    first = text.splitlines()[0]
    assert first == one_line(STATUS)
    assert "ended in BALANCING, no fault" in first and "(none)" not in text
    assert "udp_multicast 239.74.38.38 port 43838" in text and "bus unknown" not in text
    assert "21,993 frames sent" in text and "2 rejected by the E2E check" in text
    assert "twip-fw --json" in text and "{" not in text


def test_frames_the_kernel_filter_dropped_read_as_by_design_not_as_loss():
    assert "by design" in kernel_dropped_text(STATUS)
    overflow = {**STATUS, "rx_dropped_in_kernel": 3, "rx_dropped_in_kernel_counts": "overflow"}
    assert "receive-queue overflows" in kernel_dropped_text(overflow) and "lost" in kernel_dropped_text(overflow)
    assert "nothing lost" in kernel_dropped_text({**overflow, "rx_dropped_in_kernel": 0})


def test_a_fault_is_named():
    assert "fault STALE_FEEDBACK" in one_line({**STATUS, "state": "FAULT", "fault": "STALE_FEEDBACK"})


def test_json_is_an_option():
    assert build_parser().parse_args(["--json"]).json and not build_parser().parse_args([]).json
