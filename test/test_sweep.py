"""`piezo-scanner sweep`: a cell is `simulate` with the same options, bit for bit; a process pool
and a dask.distributed cluster give the same table; the derived figures on tables whose answers are
known; bad grid options end in one line; an interrupted sweep keeps its finished cells."""

import json
import math
import shlex
from concurrent.futures import ProcessPoolExecutor

import pytest

from piezo_scanner.app.cli import main
from piezo_scanner.core.config import load_params, resolve_config
from piezo_scanner.instrument.instrument import InstrumentConfig
from piezo_scanner.loop import sweep

PARAMS = load_params(resolve_config("voltage"))


def _simulate_json(args: str, capsys) -> dict:
    capsys.readouterr()
    assert main(["simulate", *shlex.split(args), "--json"]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.mark.parametrize(
    "law, ff, method",
    [
        ("pvpf", "closed-loop", "block"),  # Fig. 17: PVPF and the shaping of eq. (54)
        ("off", "closed-loop", "block"),  # Fig. 9: open loop, the shaping of eq. (7)
        ("irc", "none", "stepped"),  # IRC's drive crosses the hysteresis threshold: stepped
    ],
)
def test_the_40_hz_x095_cell_is_simulate_bit_for_bit(law, ff, method, tmp_path, capsys):
    grid = sweep.SweepGrid(
        PARAMS, laws=(law,), feedforwards=(ff,), line_rates_hz=(40.0,), perturbs=(0.95,)
    )
    out = tmp_path / "sweep.csv"
    (row,) = sweep.run_sweep(grid, None, str(out), config_name="voltage")
    (read,) = sweep.read_results(str(out))
    m = _simulate_json(row["simulate_args"], capsys)
    assert "--perturb 0.95" in row["simulate_args"] and "--frequency 40" in row["simulate_args"]
    assert m["method"] == row["method"] == method
    for r in (row, read):  # the cell, and the cell as the results file gives it back
        assert r["e_rms_pct"] == m["tracking"]["rms_central80_pct"]
        assert r["e_max_pct"] == m["tracking"]["peak_pct"]
        assert r["lines"] == m["tracking"]["lines"] >= 4
        assert r["h21_db"] == m["harmonics_db"]["h21"]
        assert r["samples"] == m["samples"]


SMALL = dict(
    laws=("off", "pvpf"),
    feedforwards=("none", "closed-loop"),
    line_rates_hz=(80.0, 160.0),
    perturbs=(1.0, 0.9),
    periods=2,
)


def _figures(rows):
    return [{k: v for k, v in r.items() if k != "cell_s"} for r in rows]


def test_a_pool_and_a_local_dask_cluster_give_the_same_table(tmp_path):
    distributed = pytest.importorskip("distributed")
    grid = sweep.SweepGrid(PARAMS, **SMALL)
    here = sweep.run_sweep(grid, None)
    with ProcessPoolExecutor(max_workers=2) as pool:
        pooled = sweep.run_sweep(grid, pool, str(tmp_path / "pool.csv"))
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=False, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        dasked = sweep.run_sweep(grid, client.get_executor(), str(tmp_path / "dask.csv"))
    assert len(here) == 16
    assert _figures(pooled) == _figures(here) == _figures(dasked)
    # the files: every cell, in the grid's order, the same figures
    assert _figures(sweep.read_results(str(tmp_path / "pool.csv"))) == _figures(here)
    assert _figures(sweep.read_results(str(tmp_path / "dask.csv"))) == _figures(here)


def _table(fn, rates=(5.0, 10.0, 20.0, 40.0, 80.0, 160.0), shifts=(0.0,)):
    return [
        {
            "law": "L",
            "feedforward": "none",
            "line_rate_hz": f,
            "perturb": 1.0 - s / 100.0,
            "shift_pct": s,
            "e_max_pct": fn(f, s),
            "e_rms_pct": fn(f, s) / 2,
        }
        for f in rates
        for s in shifts
    ]


def test_line_rate_at_1_pct_on_power_laws():
    # e = 0.01 f: 1 % at 100 Hz; e = 2e-4 f^2: at sqrt(5000) Hz (log-log interpolation is exact)
    got = sweep.line_rate_at(_table(lambda f, s: 0.01 * f), "L", "none")
    assert got["bound"] == "=" and math.isclose(got["hz"], 100.0, rel_tol=1e-12)
    got = sweep.line_rate_at(_table(lambda f, s: 2e-4 * f * f), "L", "none")
    assert got["bound"] == "=" and math.isclose(got["hz"], math.sqrt(5000.0), rel_tol=1e-12)
    # e_rms is half: 1 % at 200 Hz, beyond the grid
    assert sweep.line_rate_at(_table(lambda f, s: 0.01 * f), "L", "none", metric="e_rms_pct") == {
        "hz": 160.0,
        "bound": ">=",
    }
    assert sweep.line_rate_at(_table(lambda f, s: 3.0), "L", "none") == {"hz": 5.0, "bound": "<"}
    # the first crossing counts, even when the error comes down again later
    bump = sweep.line_rate_at(_table(lambda f, s: 2.0 if f == 20.0 else 0.1), "L", "none")
    assert bump["bound"] == "=" and 10.0 < bump["hz"] < 20.0
    assert sweep.line_rate_at([], "L", "none") == {"hz": None, "bound": None}


def test_largest_tolerated_shift_on_a_known_table():
    shifts = (0.0, 2.5, 5.0, 7.5, 10.0)
    rows = _table(lambda f, s: 0.2 * s, rates=(40.0,), shifts=shifts)  # 1 % at a 5 % shift
    assert sweep.largest_tolerated_shift(rows, "L", "none", 40.0) == {
        "shift_pct": 2.5,
        "bound": "=",
    }
    assert sweep.largest_tolerated_shift(rows, "L", "none", 40.0, threshold_pct=10.0) == {
        "shift_pct": 10.0,
        "bound": ">=",
    }
    worse = _table(lambda f, s: 5.0, rates=(40.0,), shifts=shifts)
    assert sweep.largest_tolerated_shift(worse, "L", "none", 40.0)["shift_pct"] is None


def test_damping_of_the_laws():
    """About 30 dB of damping at the resonance by PVPF (the paper, Figs. 12-13); none open loop;
    none given for a law without a linear form."""
    cfg = InstrumentConfig.from_params(PARAMS)
    assert sweep.damping_db(cfg, "off") == 0.0
    assert 25.0 < sweep.damping_db(cfg, "pvpf") < 40.0
    assert sweep.damping_db(cfg, "examples/velocity_feedback.py:VelocityFeedback") is None


@pytest.mark.parametrize(
    "option, value, words",
    [
        ("--line-rates", "40,150", ["'--line-rates'", "150", "divide the loop rate"]),
        ("--line-rates", "40,x", ["'--line-rates'", "'x'"]),
        ("--line-rates", "40,40", ["'--line-rates'", "repeated"]),
        ("--perturbs", "1,0.3", ["'--perturbs'", "0.3", "[0.5, 1.5]"]),
        ("--laws", "pvpf,lqg", ["'--laws'", "lqg", "pvpf | ppf | irc"]),
        ("--feedforwards", "none,shaped", ["'--feedforwards'", "closed-loop"]),
        ("--periods", "0", ["'--periods'", "[1, 100]"]),
    ],
)
def test_bad_grid_options_end_in_one_line(option, value, words, tmp_path, capsys):
    capsys.readouterr()
    assert main(["sweep", option, value, "--out", str(tmp_path / "s"), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "Traceback" not in err, err
    assert all(w in err for w in words), err


def test_a_closed_loop_shaping_with_a_law_without_a_linear_form_is_refused(tmp_path, capsys):
    law = "examples/velocity_feedback.py:VelocityFeedback"
    assert main(["sweep", "--laws", law, "--out", str(tmp_path / "s"), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "'--feedforwards'" in err and "linear" in err, err


def test_an_interrupted_sweep_keeps_its_cells_and_resumes(tmp_path):
    grid = sweep.SweepGrid(PARAMS, **SMALL)
    out = str(tmp_path / "sweep.csv")

    def stop_after_5(done, total, row):
        if done == 5:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        sweep.run_sweep(grid, None, out, stop_after_5)
    assert len(sweep.read_results(out)) == 5
    ran = []
    rows = sweep.run_sweep(grid, None, out, lambda d, t, r: ran.append(r), resume=True)
    assert len([r for r in ran if r is not None]) == 11  # only the cells not done before
    assert _figures(rows) == _figures(sweep.run_sweep(grid, None))
    # another grid setting: nothing is taken up again
    other = sweep.SweepGrid(PARAMS, **{**SMALL, "periods": 3})
    ran.clear()
    sweep.run_sweep(other, None, out, lambda d, t, r: ran.append(r), resume=True)
    assert len([r for r in ran if r is not None]) == 16


def test_the_command_writes_the_table_and_the_figures(tmp_path, capsys):
    out = tmp_path / "s"
    argv = ["sweep", "--laws", "off,pvpf", "--line-rates", "40,80,160", "--perturbs", "1,0.95"]
    assert main([*argv, "--periods", "2", "--out", str(out), "--workers", "2"]) == 0
    text = capsys.readouterr().out
    assert "| pvpf | closed-loop |" in text and "| off | open-loop |" in text and "24 cells" in text
    for png in ("error_vs_line_rate.png", "error_vs_shift.png"):
        assert (out / png).stat().st_size > 5000
    summary = json.loads((out / "laws.json").read_text())
    assert [e["law"] for e in summary["laws"]] == ["off", "pvpf"]
    assert len(sweep.read_results(str(out / "sweep.csv"))) == 24
    # a second sweep into the same directory needs --force or --resume
    assert main([*argv, "--out", str(out), "--workers", "1"]) == 2
    assert main([*argv, "--periods", "2", "--out", str(out), "--resume", "--no-progress"]) == 0


def test_the_help_prints(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["sweep", "--help"])
    assert exc.value.code == 0
    assert "--line-rates" in capsys.readouterr().out


def test_the_report_takes_a_finished_sweep(tmp_path):
    """`report --sweep CSV`: the two figures and the laws side by side from a results file."""
    from piezo_scanner.app import report

    grid = sweep.SweepGrid(PARAMS, **SMALL)
    csv_path = str(tmp_path / "sweep.csv")
    sweep.run_sweep(grid, None, csv_path)
    rep = report.Report(str(tmp_path / "rep"), report.Settings(short=True, sweep_results=csv_path))
    voltage = resolve_config("voltage")
    run = report.Runner(rep, {"voltage": voltage, "charge": voltage}, progress=None)
    report._tracking_sweep(rep, run)
    for png in report.FIGURES["sweep"]:
        assert (tmp_path / "rep" / png).stat().st_size > 5000
    assert rep.runs == 0  # nothing run again
    assert [e["law"] for e in rep.numbers["sweep"]["laws"]] == ["off", "pvpf"]
    assert "| pvpf | closed-loop |" in rep.sections[0] and "16 offline cells" in rep.sections[0]
