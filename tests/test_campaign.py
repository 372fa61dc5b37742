"""twip campaign (tools/campaign.py, docs/campaign.md): the spec's errors, seeding that depends on
the campaign seed and the case index alone, the task being inprocess.run's loop, the store written
row by row (a kill or Ctrl-C keeps what is done, --resume runs each missing task once), the report.

The runs here are short (a 1.5-3 s ramp-climb, tens of tasks): the checks are on what is run and
written, never on how fast."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from tools import campaign as C

REPO = Path(__file__).resolve().parents[1]
TWIP = [sys.executable, "-m", "tools.cli"]

#: a short campaign: every analytic [vary] key, a ramp from 0.3-0.6 m at 0.5-1 m/s, 3 s runs
SHORT = """
[campaign]
scenario = "ramp-climb"
runs = {runs}
seed = {seed}
controllers = {controllers}
duration_s = {duration}

[vary]
slope_deg = {{ uniform = [0.0, 20.0] }}
speed_mps = {{ choice = [0.5, 1.0] }}
ramp_start_m = {{ uniform = [0.3, 0.6] }}
ramp_length_m = {{ uniform = [2.0, 4.0] }}
payload_kg = {{ uniform = [0.0, 5.0] }}
payload_forward_m = {{ uniform = [-0.05, 0.15] }}
payload_lateral_m = {{ uniform = [-0.1, 0.1] }}
payload_height_m = {{ uniform = [0.15, 0.35] }}
payload_t_s = {{ uniform = [0.0, 1.0] }}
model_error_m_body_pct = {{ uniform = [-20.0, 20.0] }}
model_error_l_com_pct = {{ uniform = [-20.0, 20.0] }}
model_error_i2_pct = {{ uniform = [-20.0, 20.0] }}
model_error_r_wheel_pct = {{ uniform = [-20.0, 20.0] }}
sensor_bias_scale = {{ uniform = [0.0, 3.0] }}
sensor_noise_scale = {{ uniform = [0.0, 3.0] }}
motor_lag_s = {{ uniform = [0.0, 0.02] }}
control_delay_s = {{ choice = [0.0, 0.004] }}

[frontier]
bin_deg = 5.0
success_pct = 50
min_runs = 1
"""


def short_spec(
    tmp_path, runs=4, seed=11, controllers=("pid", "ndob", "ndob-pitchref"), duration=3.0, name="short.toml"
):
    text = SHORT.format(runs=runs, seed=seed, controllers=json.dumps(list(controllers)), duration=duration)
    p = tmp_path / name
    p.write_text(text)
    return p


def twip_env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


# ------------------------------------------------------------------------------------- the spec


@pytest.mark.parametrize(
    "text, where",
    [
        ("[campaign]\nrunz = 3\n", "[campaign] runz"),
        ("[campaign]\nruns = 0\n", "[campaign] runs"),
        ("[campaign]\nscenario = 'moon-walk'\n", "[campaign] scenario"),
        ("[campaign]\ncontrollers = ['pid', 'lqr']\n", "[campaign] controllers"),
        ("[campaign]\ncontrollers = ['pid', 'pid']\n", "[campaign] controllers"),
        ("[campaign]\nworld = 'flat-earth'\n", "[campaign] world"),
        ("[campaign]\nduration_s = 0.0\n", "[campaign] duration_s"),
        ("[vary]\nslope = 3.0\n", "[vary] slope"),
        ("[vary]\nslope_deg = { uniform = [10.0, 5.0] }\n", "[vary] slope_deg"),
        ("[vary]\nslope_deg = { uniform = [5.0] }\n", "[vary] slope_deg"),
        ("[vary]\nslope_deg = { normal = [0.0, 5.0] }\n", "[vary] slope_deg"),
        ("[vary]\nslope_deg = { uniform = [0.0, 45.0] }\n", "[vary] slope_deg"),
        ("[vary]\npayload_kg = -1.0\n", "[vary] payload_kg"),
        ("[vary]\nspeed_mps = { choice = [] }\n", "[vary] speed_mps"),
        ("[vary]\nfriction = { uniform = [0.3, 1.0] }\n", "[vary] friction"),  # analytic world: no ground
        ("[frontier]\nbin_deg = 0.0\n", "[frontier] bin_deg"),
        ("[frontier]\nwidth = 2.0\n", "[frontier] width"),
        ("[sweep]\nx = 1\n", "[sweep]"),
        ("[campaign\n", "not TOML"),
    ],
)
def test_spec_errors_name_the_file_and_the_key(text, where):
    with pytest.raises(C.SpecError) as e:
        C.parse_spec(text, "bad.toml")
    assert str(e.value).startswith("bad.toml: "), e.value
    assert where in str(e.value), e.value


def test_the_shipped_specs_parse():
    for p in sorted((REPO / "campaigns").glob("*.toml")):
        spec = C.load_spec(p)
        assert spec.runs >= 1 and spec.controllers
    fr = C.load_spec(REPO / "campaigns" / "frontier.toml")
    assert fr.runs == 1000 and fr.controllers == ("pid", "ndob", "ndob-pitchref")
    assert fr.dist("speed_mps") == C.Dist("const", (1.5,))
    assert fr.dist("payload_kg") == C.Dist("uniform", (0.0, 5.0))
    for k in C.MODEL_ERROR_KEYS:
        assert fr.dist(k) == C.Dist("uniform", (-20.0, 20.0)), k


def test_cli_spec_errors_are_usage_errors(tmp_path, capsys):
    from tools import cli

    p = tmp_path / "bad.toml"
    p.write_text("[vary]\nslope_deg = { uniform = [10.0, 5.0] }\n")
    rc = cli.main(["campaign", str(p), "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "[vary] slope_deg" in err, (rc, err)
    rc = cli.main(["campaign", str(short_spec(tmp_path)), "--controllers", "pid,lqr", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "lqr" in err, (rc, err)
    rc = cli.main(["campaign", str(short_spec(tmp_path)), "--address", "10.0.0.1:6379", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2 and "--backend ray" in err, (rc, err)
    assert not (tmp_path / "o").exists()


# ------------------------------------------------------------------------------------- seeding


def test_a_case_depends_on_the_seed_and_its_index_alone(tmp_path):
    small = C.load_spec(short_spec(tmp_path, runs=3))
    big = C.with_overrides(small, runs=500)
    for i in range(3):
        assert C.draw_case(small, i) == C.draw_case(big, i)
    cases = [C.draw_case(big, i) for i in range(500)]
    # the cases differ from each other, and every distribution is drawn within its bounds
    assert len({c["sensor_seed"] for c in cases}) == 500
    for key, dist in big.vary:
        vals = [c[key] for c in cases]
        if dist.kind == "uniform":
            assert min(vals) >= dist.args[0] and max(vals) <= dist.args[1], key
            assert np.std(vals) > 0.2 * (dist.args[1] - dist.args[0]), key
        else:
            assert set(vals) == set(dist.args), key
    other = C.with_overrides(small, seed=12)
    assert C.draw_case(other, 0) != C.draw_case(small, 0)


def test_rows_do_not_depend_on_the_workers_or_the_order(tmp_path):
    spec = C.load_spec(short_spec(tmp_path, runs=4, duration=1.5))
    one = C.run_campaign(spec, tmp_path / "w1", workers=1)
    two = C.run_campaign(spec, tmp_path / "w2", workers=2)
    assert one["ran"] == two["ran"] == 12
    assert (tmp_path / "w1" / "runs.json").read_text() == (tmp_path / "w2" / "runs.json").read_text()
    # a task alone (what --only runs), in another order, gives its row again
    by_task = {(r["index"], r["controller"]): r for r in one["rows"]}
    for i, c in [(3, "ndob"), (0, "pid"), (2, "ndob-pitchref")]:
        assert C.run_task(spec, i, c) == by_task[(i, c)]


# ------------------------------------------------------------------------------------- the task


def test_the_task_without_delay_is_inprocess_run_bit_for_bit(tmp_path):
    from tools import inprocess

    spec = C.load_spec(short_spec(tmp_path, duration=2.0))
    case = C.draw_case(spec, 1)
    sc = C.case_scenario(spec, case)
    assert sc.payload_events and sc.ramp_start_m == pytest.approx(case["ramp_start_m"])
    pp, sp = C.case_plant(case), C.case_sensors(case)
    a = C.simulate(sc, "ndob-pitchref", pp, sp, delay_ticks=0)
    b = inprocess.run(sc, "ndob-pitchref", plant_params=pp, sensor_params=sp)
    assert a.n == b.n > 0
    from tools.record import FIELDS

    for k in FIELDS:
        assert np.array_equal(a[k], b[k]), k
    late = C.simulate(sc, "ndob-pitchref", pp, sp, delay_ticks=2)
    assert late["tau_r_nm"][0] == a["tau_r_nm"][0]  # the controller is the same ...
    assert not np.array_equal(late["v_mps"], a["v_mps"])  # ... its torque arrives 2 ticks late


def test_the_case_reaches_the_true_robot_and_its_sensors(tmp_path):
    from sim_bus.plant import PlantParams
    from sim_bus.sensors import SensorParams

    spec = C.load_spec(short_spec(tmp_path))
    case = dict(C.draw_case(spec, 0))
    case.update(model_error_m_body_pct=10.0, model_error_r_wheel_pct=-20.0, sensor_noise_scale=2.0, motor_lag_s=0.01)
    pp, p0 = C.case_plant(case), PlantParams()
    assert pp.m_body_kg == pytest.approx(1.1 * p0.m_body_kg)
    assert pp.r_wheel_m == pytest.approx(0.8 * p0.r_wheel_m)
    assert pp.motor_lag_s == 0.01
    assert C.case_sensors(case).gyro_noise_rps == pytest.approx(2.0 * SensorParams().gyro_noise_rps)


def test_friction_needs_the_mujoco_world_and_becomes_a_ground_patch(tmp_path):
    text = "[campaign]\nworld = 'mujoco'\nruns = 2\n[vary]\nfriction = { uniform = [0.3, 0.9] }\n"
    spec = C.parse_spec(text, "mu.toml")
    case = C.draw_case(spec, 0)
    sc = C.case_scenario(spec, case)
    assert 0.3 <= case["friction"] <= 0.9
    assert sc.ground and sc.ground[0].mu == case["friction"]
    with pytest.raises(C.SpecError, match=r"\[vary\] friction"):
        C.with_overrides(spec, world="analytic")


def test_only_reruns_one_case_and_gives_its_row(tmp_path, capsys):
    from tools import cli

    spec_path = short_spec(tmp_path, runs=3, duration=1.5)
    spec = C.load_spec(spec_path)
    row = C.run_task(spec, 2, "ndob")
    assert row["rerun"] == f"twip campaign {spec_path} --seed 11 --only 2 --controllers ndob"
    rc = cli.main(["campaign", str(spec_path), "--seed", "11", "--only", "2", "--controllers", "ndob", "--json"])
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["rows"] == [row]


# ------------------------------------------------------------------------------------- the store


def _lines(path):
    return [json.loads(x) for x in Path(path).read_text().splitlines()]


def _tasks(rows):
    return [(r["index"], r["controller"]) for r in rows]


def _wait_lines(path, n, proc, timeout_s=300.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        assert proc.poll() is None, "the campaign ended before the kill: make it longer"
        if path.exists() and path.read_text().count("\n") >= n:
            return
        time.sleep(0.02)
    raise AssertionError(f"fewer than {n} rows in {path} after {timeout_s} s")


# 50 runs, killed and resumed: make test-all (make test resumes a store cut short in
# test_resume_drops_a_line_cut_short_and_runs_that_task_again, and runs campaigns of a few runs)
@pytest.mark.full
@pytest.mark.parametrize("how", ["SIGKILL", "SIGINT"])
def test_a_killed_campaign_resumes_with_no_run_lost_or_run_twice(tmp_path, how):
    spec_path = short_spec(tmp_path, runs=50, controllers=("pid", "ndob"), duration=2.0)
    spec = C.load_spec(spec_path)
    out = tmp_path / "out"
    argv = [*TWIP, "campaign", str(spec_path), "--workers", "2", "--out", str(out), "--json"]
    proc = subprocess.Popen(
        argv,
        cwd=tmp_path,
        env=twip_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        start_new_session=True,
        # SIGINT as a terminal's Ctrl-C delivers it, even where this test runs in a background job
        # (which inherits SIGINT ignored: Python then installs no KeyboardInterrupt handler)
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    try:
        _wait_lines(out / "runs.jsonl", 6, proc)
        # the whole group: the pool's workers with their parent (SIGINT: the parent cancels the pool)
        os.killpg(proc.pid, getattr(signal, how))
        _, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    if how == "SIGINT":
        assert proc.returncode == 130, err.decode()
        assert b"--resume" in err, err.decode()
    else:
        assert proc.returncode == -signal.SIGKILL
    kept = C.read_rows(out / "runs.jsonl")
    assert 6 <= len(kept) < 100
    assert len(set(_tasks(kept))) == len(kept)
    res = subprocess.run(
        [*argv, "--resume"], cwd=tmp_path, env=twip_env(), capture_output=True, timeout=600, check=False
    )
    assert res.returncode == 0, res.stderr.decode()
    rep = json.loads(res.stdout)
    assert rep["timing"]["runs_this_call"] == 100 - len(kept)  # each missing task run once
    rows = _lines(out / "runs.jsonl")
    assert rows[: len(kept)] == kept  # the rows done before the kill are kept as they were
    assert sorted(_tasks(rows)) == sorted(C.tasks_of(spec)), "a run lost or run twice"
    with open(out / "runs.csv", newline="") as f:
        csv_rows = list(csv.DictReader(f))
    assert sorted((int(r["index"]), r["controller"]) for r in csv_rows) == sorted(C.tasks_of(spec))
    assert [r["index"] for r in json.loads((out / "runs.json").read_text())] == sorted(i for i, _ in C.tasks_of(spec))
    # the rows are those of the tasks run alone (an uninterrupted campaign's): a few from each side of the kill
    for r in rows[:2] + rows[-3:]:
        assert C.run_task(spec, r["index"], r["controller"]) == r


def test_resume_drops_a_line_cut_short_and_runs_that_task_again(tmp_path):
    spec = C.load_spec(short_spec(tmp_path, runs=3, controllers=("pid",), duration=1.5))
    out = tmp_path / "out"
    C.run_campaign(spec, out, workers=1)
    lines = (out / "runs.jsonl").read_text().splitlines(keepends=True)
    # a kill while the last row was being written: half a line, no newline
    (out / "runs.jsonl").write_text("".join(lines[:1]) + lines[1][:40])
    res = C.run_campaign(spec, out, workers=1, resume=True)
    assert res["ran"] == 2
    rows = _lines(out / "runs.jsonl")
    assert sorted(_tasks(rows)) == [(0, "pid"), (1, "pid"), (2, "pid")]
    assert (out / "runs.csv").read_text().count("\n") == 4  # header and three rows
    # nothing left: a second resume runs nothing
    assert C.run_campaign(spec, out, workers=1, resume=True)["ran"] == 0


def test_the_store_refuses_to_mix_campaigns(tmp_path):
    spec = C.load_spec(short_spec(tmp_path, runs=1, controllers=("pid",), duration=1.0))
    out = tmp_path / "out"
    C.run_campaign(spec, out)
    with pytest.raises(C.SpecError, match="--resume"):
        C.run_campaign(spec, out)
    with pytest.raises(C.SpecError, match="seed"):
        C.run_campaign(C.with_overrides(spec, seed=99), out, resume=True)
    other = C.load_spec(short_spec(tmp_path, runs=1, controllers=("pid",), duration=1.1, name="other.toml"))
    with pytest.raises(C.SpecError, match="spec_sha256"):
        C.run_campaign(other, out, resume=True)
    # more runs of the same campaign: --runs grows it, the first rows stay
    more = C.run_campaign(C.with_overrides(spec, runs=2), out, resume=True)
    assert more["ran"] == 1 and sorted(_tasks(more["rows"])) == [(0, "pid"), (1, "pid")]


# ------------------------------------------------------------------------------------- the report


def test_the_report_tables_csv_json_and_figures(tmp_path, capsys):
    from tools import cli

    spec_path = short_spec(tmp_path, runs=6, duration=2.0)
    out = tmp_path / "out"
    rc = cli.main(["campaign", str(spec_path), "--workers", "1", "--out", str(out), "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert rc == 0
    with open(out / "runs.csv", newline="") as f:
        reader = csv.DictReader(f)
        csv_rows = list(reader)
    assert tuple(reader.fieldnames) == C.ROW_KEYS + ("error",)  # error: empty but in an error row
    rows = json.loads((out / "runs.json").read_text())
    assert len(csv_rows) == len(rows) == 18
    assert [t["controller"] for t in rep["table"]] == ["pid", "ndob", "ndob-pitchref"]
    for t in rep["table"]:
        rs = [r for r in rows if r["controller"] == t["controller"]]
        assert t["runs"] == 6
        assert t["fell"] == sum(r["fell"] for r in rs)
        assert t["success"] == sum(r["success"] for r in rs)
        up = [r["velocity_rmse_mps"] for r in rs if not r["fell"] and r["velocity_rmse_mps"] is not None]
        if up:
            assert t["velocity_rmse_mps_median"] == pytest.approx(np.median(up), abs=1e-6)
    assert len(rep["worst"]) == 10
    assert all(w["rerun"].startswith(f"twip campaign {spec_path} --seed 11 --only ") for w in rep["worst"])
    bad = [C.badness(w) for w in rep["worst"]]
    assert bad == sorted(bad, reverse=True)
    assert {Path(p).name for p in rep["plots"]} == {
        "success_vs_slope.png",
        "success_vs_model_error.png",
        "metric_histograms.png",
    }
    for p in rep["plots"]:
        assert Path(p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((out / "summary.json").read_text())["table"] == rep["table"]
    # --report makes the same report from the rows on disk, without running
    rc = cli.main(["campaign", str(spec_path), "--out", str(out), "--report", "--json"])
    again = json.loads(capsys.readouterr().out)
    assert rc == 0 and again["table"] == rep["table"] and again["frontier"] == rep["frontier"]
    rc = cli.main(["campaign", str(spec_path), "--out", str(out), "--report"])
    text = capsys.readouterr().out
    assert "ndob-pitchref" in text and "frontier" in text and "--only" in text


def _row(c, slope, ok, fell=False):
    return {"controller": c, "slope_deg": slope, "success": ok, "fell": fell, "recovered": ok}


def test_the_frontier_is_the_last_passing_bin_of_the_unbroken_run_from_the_shallowest():
    rule = C.Frontier(bin_deg=5.0, success_pct=80, min_runs=3)
    rows = []
    for s in (1, 2, 3, 6, 7, 8, 11, 12, 13, 14, 16, 17, 18):
        rows.append(_row("pid", s, s < 12))  # 10-15: 1 of 4 (25 %) fails
        rows.append(_row("ndob", s, True))
    rows.append(_row("ndob", 16.5, False))  # 15-20: 3 of 4 (75 %) fails
    rows.append(_row("ndob", 21.0, True))  # 20-25: one run, too few (and past the failing bin)
    fr = {e["controller"]: e for e in C.frontier(rows, ["pid", "ndob"], rule)}
    assert fr["pid"]["frontier_slope_deg"] == 10.0
    assert fr["pid"]["first_failing_bin"] == {"slope_deg": [10.0, 15.0], "runs": 4, "success": 1}
    assert fr["ndob"]["frontier_slope_deg"] == 15.0
    assert fr["ndob"]["first_failing_bin"]["slope_deg"] == [15.0, 20.0]
    assert not fr["pid"]["at_least"] and not fr["ndob"]["at_least"]
    none = C.frontier([_row("pid", 1, False)] * 3, ["pid"], rule)[0]
    assert none["frontier_slope_deg"] is None
    # every bin passes: the frontier is beyond the steepest slope run, a lower bound
    every = C.frontier([_row("pid", s, True) for s in (1, 2, 3, 6, 7, 9)], ["pid"], rule)[0]
    assert every["frontier_slope_deg"] == 10.0 and every["at_least"] and every["first_failing_bin"] is None


# ------------------------------------------------------------------------------------- packaging


def test_ray_is_imported_only_for_the_ray_backend():
    code = (
        "import sys; import tools.cli, tools.campaign, tools.cli.campaign; "
        "assert 'ray' not in sys.modules, 'ray imported'; print('ok')"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, check=False)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr


def test_ray_backend_without_ray_says_how_to_install_it(tmp_path, monkeypatch):
    import builtins

    real = builtins.__import__

    def no_ray(name, *a, **k):
        if name == "ray" or name.startswith("ray."):
            raise ImportError("No module named 'ray'")
        return real(name, *a, **k)

    monkeypatch.setattr(builtins, "__import__", no_ray)
    spec = C.load_spec(short_spec(tmp_path, runs=1, controllers=("pid",), duration=1.0))
    with pytest.raises(C.SpecError, match=r"twip\[ray\]"):
        C.run_campaign(spec, tmp_path / "out", backend="ray")


def test_a_mujoco_campaign_runs_its_friction(tmp_path):
    pytest.importorskip("mujoco", reason="the mujoco package is not installed (the sim extra)")
    text = (
        "[campaign]\nworld = 'mujoco'\nruns = 1\nduration_s = 0.5\ncontrollers = ['ndob']\n"
        "[vary]\nfriction = { choice = [0.6, 0.3] }\nspeed_mps = 0.5\n"
    )
    spec = C.parse_spec(text, "mu.toml")
    row = C.run_task(spec, 0, "ndob")
    assert row["friction"] in (0.6, 0.3) and row["fell"] is False
    assert row["rerun"] == "twip campaign mu.toml --seed 0 --only 0 --controllers ndob --world mujoco"


def test_a_wheel_radius_error_is_judged_against_the_speed_the_controller_measures(tmp_path):
    """With r_true = 1.15 r_model the encoders read 15 % slow: every controller drives 15 % fast in
    truth. The metrics judge v against v_cmd * 1.15 (tools.campaign.judged), else it never recovers."""
    text = (
        "[campaign]\nruns = 1\nduration_s = 9.0\ncontrollers = ['ndob-pitchref']\n"
        "[vary]\nslope_deg = 0.0\nspeed_mps = 0.5\nramp_start_m = 0.5\nmodel_error_r_wheel_pct = {}\n"
    )
    v_end = {}
    for err in (0.0, 15.0):
        spec = C.parse_spec(text.format(err), "r.toml")
        case = C.draw_case(spec, 0)
        sc = C.case_scenario(spec, case)
        rec = C.simulate(sc, "ndob-pitchref", C.case_plant(case), C.case_sensors(case))
        v_end[err] = float(np.mean(rec["v_mps"][-250:]))
    assert v_end[15.0] / v_end[0.0] == pytest.approx(1.15, abs=0.01)  # the same loop, 15 % fast in truth
    from tools import metrics as M

    assert M.compute(rec, sc)["recovered"] is False  # against v_cmd itself
    row = C.run_task(spec, 0, "ndob-pitchref")
    assert row["recovered"] is True and row["success"] is True


# ------------------------------------------------------------------------------ error rows


def test_a_task_that_raises_is_an_error_row_and_the_campaign_goes_on(tmp_path, capsys, monkeypatch):
    """The test hook makes task (1, pid) raise: the campaign runs the others, the error row has the
    traceback's last line and its re-run command, the report counts it, exit 1; --resume does not run it
    again, --resume --retry-errors does (and, the hook gone, the campaign is whole: exit 0)."""
    from tools import cli

    spec_path = short_spec(tmp_path, runs=3, controllers=("pid",), duration=1.0)
    out = tmp_path / "out"
    monkeypatch.setenv(C.RAISE_ENV, "1:pid")
    rc = cli.main(["campaign", str(spec_path), "--workers", "1", "--out", str(out), "--json"])
    rep = json.loads(capsys.readouterr().out)
    assert rc == 1
    rows = json.loads((out / "runs.json").read_text())
    assert [r["index"] for r in rows] == [0, 1, 2]
    (err,) = [r for r in rows if C.is_error(r)]
    assert err["index"] == 1 and err["controller"] == "pid" and err["success"] is False and err["fell"] is None
    assert err["error"] == f"RuntimeError: {C.RAISE_ENV}=1:pid: the test hook made task 1 pid raise"
    assert err["rerun"] == f"twip campaign {spec_path} --seed 11 --only 1 --controllers pid"
    assert rep["errors"] == 1 and rep["rows"] == 3
    assert rep["error_rows"] == [{k: err[k] for k in ("index", "controller", "error", "rerun")}]
    assert sum(t["runs"] for t in rep["table"]) == 2  # the tables are of the runs that ran
    assert err["sensor_seed"] == C.draw_case(C.load_spec(spec_path), 1)["sensor_seed"]  # the case, as drawn
    text = C.format_report(rep)
    assert "errors: 1 of 3 runs raised" in text and err["rerun"] in text
    # --resume: the error row counts as done (the hook still set, it would raise again: it is not run)
    res = C.run_campaign(C.load_spec(spec_path), out, resume=True)
    assert res["ran"] == 0 and res["errors"] == 1
    monkeypatch.delenv(C.RAISE_ENV)
    rc = cli.main(["campaign", str(spec_path), "--workers", "1", "--out", str(out), "--resume", "--json"])
    assert rc == 1 and json.loads(capsys.readouterr().out)["errors"] == 1
    rc = cli.main(
        ["campaign", str(spec_path), "--workers", "1", "--out", str(out), "--resume", "--retry-errors", "--json"]
    )
    rep = json.loads(capsys.readouterr().out)
    assert rc == 0 and rep["errors"] == 0 and rep["timing"]["runs_this_call"] == 1
    rows = json.loads((out / "runs.json").read_text())
    assert [r["index"] for r in rows] == [0, 1, 2] and not any(C.is_error(r) for r in rows)
    assert rows[1] == C.run_task(C.load_spec(spec_path), 1, "pid")
    assert len(_lines(out / "runs.jsonl")) == 3  # the error row replaced, not kept beside
    assert cli.main(["campaign", str(spec_path), "--out", str(out), "--retry-errors"]) == 2  # needs --resume


def test_on_the_process_pool_an_error_row_too_and_exit_1(tmp_path):
    """The real command, two workers: the task raising in a worker is an error row, the others run."""
    spec_path = short_spec(tmp_path, runs=3, controllers=("pid",), duration=1.0)
    out = tmp_path / "out"
    env = twip_env()
    env[C.RAISE_ENV] = "2"
    p = subprocess.run(
        [*TWIP, "campaign", str(spec_path), "--workers", "2", "--out", str(out)],
        env=env,
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert p.returncode == 1, p.stderr
    assert "1 of 3 runs raised" in p.stderr and "--retry-errors" in p.stderr
    assert "errors: 1 of 3 runs raised" in p.stdout
    rows = json.loads((out / "runs.json").read_text())
    assert [(r["index"], C.is_error(r)) for r in rows] == [(0, False), (1, False), (2, True)]
    with open(out / "runs.csv", newline="") as f:
        csv_rows = list(csv.DictReader(f))
    assert [r["error"] for r in csv_rows if r["index"] == "2"] == [rows[2]["error"]]


# ----------------------------------------------------------------- scenarios and contact keys


def test_every_scenario_is_a_campaign_scenario_and_contact_ones_need_mujoco():
    from sim_bus.scenarios import ALL_BUILDERS, CONTACT_BUILDERS

    for name in ALL_BUILDERS:
        spec = C.parse_spec(f"[campaign]\nscenario = '{name}'\n", "s.toml")
        assert spec.world == ("mujoco" if name in CONTACT_BUILDERS else "analytic")
    with pytest.raises(C.SpecError, match=r"\[campaign\] world.*world = mujoco"):
        C.parse_spec("[campaign]\nscenario = 'kerb'\nworld = 'analytic'\n", "k.toml")
    spec = C.parse_spec("[campaign]\nscenario = 'kerb'\n", "k.toml")
    with pytest.raises(C.SpecError, match="world = mujoco"):
        C.with_overrides(spec, world="analytic")
    with pytest.raises(C.SpecError, match=r"\[vary\] patch_mu.*no FrictionPatch.*ice-patch"):
        C.parse_spec("[campaign]\nscenario = 'ramp-climb'\nworld = 'mujoco'\n[vary]\npatch_mu = 0.3\n", "p.toml")
    with pytest.raises(C.SpecError, match=r"\[vary\] kerb_height_m.*no Kerb"):
        C.parse_spec("[campaign]\nscenario = 'ice-patch'\n[vary]\nkerb_height_m = 0.03\n", "p.toml")


def test_the_patch_keys_move_and_change_the_scenarios_patch():
    from sim_bus.scenarios import FrictionPatch, Kerb, build

    text = (
        "[campaign]\nscenario = 'ice-patch'\n[vary]\nramp_start_m = 5.0\npatch_mu = 0.35\n"
        "patch_start_m = 2.0\npatch_length_m = 1.5\nfriction = 0.8\n"
    )
    spec = C.parse_spec(text, "p.toml")
    sc = C.case_scenario(spec, C.draw_case(spec, 0))
    assert sc.ramp_start_m == 5.0
    whole, patch = sc.ground  # the case's ground friction first, the scenario's patch after it (it wins there)
    assert whole.mu == 0.8 and whole.start_m < 0.0 < 100.0 < whole.end_m
    assert patch == FrictionPatch(7.0, 8.5, 0.35)
    # the ramp moved alone: the patch moves with it (4 m after entry, 3 m long, mu 0.2)
    spec = C.parse_spec("[campaign]\nscenario = 'ice-patch'\n[vary]\nramp_start_m = 5.0\n", "p.toml")
    assert C.case_scenario(spec, C.draw_case(spec, 0)).ground == (FrictionPatch(9.0, 12.0, 0.2),)
    spec = C.parse_spec("[campaign]\nscenario = 'kerb'\n[vary]\nkerb_height_m = 0.05\n", "k.toml")
    assert C.case_scenario(spec, C.draw_case(spec, 0)).ground == (Kerb(build("kerb").ground[0].at_m, 0.05),)


def test_the_slip_hold_is_a_campaign_key_that_reaches_the_controller(tmp_path, monkeypatch):
    text = "[campaign]\nruns = 2\nduration_s = 0.2\ncontrollers = ['ndob']\n[vary]\nslip_threshold_mps = {}\n"
    seen = []
    real = C.simulate

    def spy(*a, **k):
        seen.append(a[6].slip_threshold_mps)
        return real(*a, **k)

    monkeypatch.setattr(C, "simulate", spy)
    spec = C.parse_spec(text.format("{ choice = [0.0, 0.1] }"), "s.toml")
    rows = [C.run_task(spec, i, "ndob") for i in range(2)]
    assert [r["slip_threshold_mps"] for r in rows] == seen and set(seen) <= {0.0, 0.1}
    assert tuple(rows[0]) == C.row_keys(spec) and "slip_threshold_mps" in C.row_keys(spec)
    # a spec that does not vary it: the rows keep their keys of before, and the hold is off
    plain = C.parse_spec("[campaign]\nruns = 1\nduration_s = 0.2\n", "p.toml")
    assert tuple(C.run_task(plain, 0, "pid")) == C.ROW_KEYS and seen[-1] == 0.0


def test_a_contact_campaign_row_has_the_slip_metrics(tmp_path):
    pytest.importorskip("mujoco", reason="the mujoco package is not installed (the sim extra)")
    text = "[campaign]\nscenario = 'ice-start'\nduration_s = 0.3\n[vary]\npatch_mu = 0.6\n"
    spec = C.parse_spec(text, "ice.toml")
    row = C.run_task(spec, 0, "pid")
    assert row["patch_mu"] == 0.6 and row["fell"] is False
    assert row["peak_slip_mps"] is not None and row["slip_time_s"] == 0.0
    assert row["rerun"].endswith("--world mujoco")


def test_twip_scenarios_lists_every_scenario_with_its_worlds(capsys):
    from sim_bus.scenarios import ALL_BUILDERS, CONTACT_BUILDERS
    from tools import cli

    assert cli.main(["scenarios", "--json"]) == 0
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    assert set(rows) == set(ALL_BUILDERS)
    for n, r in rows.items():
        assert r["worlds"] == (["mujoco"] if n in CONTACT_BUILDERS else ["analytic", "mujoco"]) and r["campaign"]


def test_the_friction_limit_table_and_figure(tmp_path):
    """Runs placed by their friction margin mu / tan(slope) (mu: the least friction on the way); a controller
    'climbs from' the lowest margin of the unbroken run of passing bins from the largest down; the figure
    is written (the physics line drawn in is checked by eye: docs/campaign.md)."""
    import math as m_

    def row(c, mu, slope, ok, hold=0.0, patch=None):
        return {
            "index": len(rows),
            "controller": c,
            "friction": mu,
            "patch_mu": patch,
            "slope_deg": slope,
            "success": ok,
            "fell": not ok,
            "slip_threshold_mps": hold,
        }

    rows: list = []
    t10 = m_.tan(m_.radians(10.0))
    for k in range(5):
        rows.append(row("pid", 0.9 * t10, 10.0, False))  # below the limit: 0.8-1
        rows.append(row("pid", 1.1 * t10, 10.0, k > 0))  # 1-1.25: 80 %
        rows.append(row("pid", 1.6 * t10, 10.0, True))  # 1.5-2
        rows.append(row("pid", 0.5, 0.0, True))  # flat: margin infinite
        rows.append(row("pid", 1.1 * t10, 10.0, True, hold=0.1))
    assert C.least_friction({"friction": None, "patch_mu": 0.3}) == 0.3  # a patch on dry ground
    assert C.least_friction({"friction": 0.2, "patch_mu": 0.3}) == 0.2
    assert C.friction_margin({"friction": 0.5, "slope_deg": 0.0}) == m_.inf
    off, on = C.friction_limit(rows, ["pid"], 90.0)
    assert (off["slip_hold"], on["slip_hold"]) == ("off", "on 0.1")
    assert [b["runs"] for b in off["bins"]] == [0, 5, 5, 0, 5, 0, 5]
    assert [b["success"] for b in off["bins"]] == [0, 0, 4, 0, 5, 0, 5]
    assert off["needs_margin"] == 1.5 and on["needs_margin"] == 1.0
    assert off["stays_up_margin"] == 1.5 and [b["up"] for b in off["bins"]] == [0, 0, 4, 0, 5, 0, 5]
    text = C.format_friction_limit([off, on], 90.0)
    assert "mu >= 1.5 tan" in text and "80/80% of 5" in text
    spec = C.parse_spec("[campaign]\nworld = 'mujoco'\n[vary]\nfriction = 0.5\n", "f.toml")
    p = C.friction_slope_figure(rows, ["pid"], spec, tmp_path / "f.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_small_wheel_spec_draws_the_sign_that_hurts():
    sw = C.load_spec(REPO / "campaigns" / "frontier-small-wheel.toml")
    assert sw.dist("model_error_r_wheel_pct") == C.Dist("uniform", (-20.0, 0.0))
    assert sw.dist("model_error_l_com_pct") == C.Dist("uniform", (0.0, 20.0))
    case = C.draw_case(sw, 3)
    assert -20.0 <= case["model_error_r_wheel_pct"] <= 0.0 <= case["model_error_l_com_pct"] <= 20.0


def test_the_report_gives_success_per_model_error_bin_beside_the_slope_bins():
    spec = C.parse_spec(
        "[campaign]\nruns = 4\n[vary]\nslope_deg = { uniform = [0.0, 4.0] }\n"
        "model_error_r_wheel_pct = { uniform = [-20.0, 20.0] }\n[frontier]\nbin_deg = 2.0\n"
    )
    rows = []
    for c in ("pid", "ndob-pitchref"):
        for i, (slope, err) in enumerate([(1.0, -15.0), (1.5, -12.0), (3.0, 5.0), (3.5, 15.0)]):
            ok = c == "pid" or err > -10.0  # the proposed one fails where the wheel is smaller
            row = _row(c, slope, ok)
            row.update(index=i, model_error_r_wheel_pct=err, max_model_error_pct=abs(err), payload_kg=0.0)
            row.update(velocity_rmse_mps=0.1, rerun="")
            rows.append(row)
    sb = C.success_by_bin(rows, ["pid", "ndob-pitchref"], spec)
    assert list(sb) == ["slope_deg", "model_error_r_wheel_pct"]  # the keys the spec varies, slope first
    wheel = {b["bin"][0]: (b["success"], b["runs"]) for b in sb["model_error_r_wheel_pct"]["ndob-pitchref"]}
    assert wheel == {-20.0: (2 - 2, 2), -10.0: (0, 0), 0.0: (1, 1), 10.0: (1, 1)}
    assert {b["bin"][0]: b["success"] for b in sb["slope_deg"]["ndob-pitchref"]} == {0.0: 0, 2.0: 2}
    text = C.format_bins(sb)
    assert "wheel radius error, %" in text and "-20..-10" in text and "0/2" in text


def test_a_spec_sets_the_controllers_parameters(monkeypatch):
    # GIVEN the opt-in lean reference's spec: frontier.toml's cases with a [controller] table
    fr = C.load_spec(REPO / "campaigns" / "frontier.toml")
    rl = C.load_spec(REPO / "campaigns" / "frontier-robust-lean.toml")
    assert fr.controller == () and fr.controller_params() == C.ControllerParams()
    p = rl.controller_params()
    assert (p.theta_ref_pitch_row_tau_s, p.theta_ref_limit_rad) == (0.5, 0.45)
    assert rl.vary == fr.vary and rl.seed == fr.seed and rl.controllers == ("ndob-pitchref",)
    assert all(C.draw_case(rl, i) == C.draw_case(fr, i) for i in (0, 616))  # the same cases
    # WHEN a case runs THEN the controller gets those parameters
    seen = []

    def fake(sc, mode, plant_params, sensor_params, delay_ticks=0, world="analytic", params=None, robot=None):
        seen.append(params)
        raise RuntimeError("stop")

    monkeypatch.setattr(C, "simulate", fake)
    with pytest.raises(RuntimeError):
        C.run_task(rl, 616, "ndob-pitchref")
    assert seen == [p]
    # AND a bad table is a one-line error naming the key
    for text, where in [
        ("[controller]\nmode = 'pid'\n", "[controller] mode"),
        ("[controller]\nno_such_gain = 1.0\n", "[controller] no_such_gain"),
        ("[controller]\ntheta_ref_pitch_row_tau_s = 99.0\n", "theta_ref_pitch_row_tau_s"),
        ("[controller]\nslip_threshold_mps = 0.1\n", "[controller] slip_threshold_mps"),  # a [vary] key
    ]:
        with pytest.raises(C.SpecError, match=r"\[controller\]") as e:
            C.parse_spec(text, "bad.toml")
        assert where in str(e.value) and "\n" not in str(e.value), e.value
