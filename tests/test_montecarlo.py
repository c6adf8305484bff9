"""Tests for the Monte Carlo study (studies.montecarlo, studies.figures, the CLI)."""
from __future__ import annotations

import csv
import os

import numpy as np
import pytest

from calib.errors import InputError
from studies import montecarlo as mc


def _read_csv(path):
    with open(path, newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


# --- one cell -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def default_rows():
    return {r["method"]: r for r in mc.run_cell("default", 3, mc.ALL_METHODS)}


def test_run_cell_scores_every_method_against_truth(default_rows):
    assert set(default_rows) == set(mc.ALL_METHODS)
    for m, r in default_rows.items():
        assert set(r) <= set(mc.COLUMNS)
        assert r["ok"], (m, r["reason"])
        assert r["n_heldout"] > 150
        assert 0 < r["mean_mm"] <= r["p95_mm"] <= r["max_mm"]
        assert r["mean_mm"] <= r["rms_mm"] <= r["max_mm"]
        assert r["fit_s"] >= 0
        assert sum(r[f"bin_n_x{k}"] for k in range(mc.N_BINS)) == r["n_heldout"]
        assert r["belt_yaw_deg"] == 1.0 and r["touch_heights_mm"] == "0|0|50|100|150"
    # the study's premise on the default cell: joint beats the paper's methods, traditional
    # (belt assumed aligned with robot x, 1° yaw) is far worse
    j = default_rows["joint"]
    assert j["mean_mm"] < default_rows["paper-lsq"]["mean_mm"]
    assert j["mean_mm"] < default_rows["paper"]["mean_mm"]
    assert default_rows["traditional"]["mean_mm"] > 5 * j["mean_mm"]
    # u95 only where a covariance exists; the joint one covers about 95 %
    assert np.isnan(default_rows["paper"].get("coverage_u95", np.nan))
    assert 0.85 <= j["coverage_u95"] <= 1.0
    # the Cramér–Rao prediction of this cell, near the joint method's RMS error
    assert 0.6 < j["rms_mm"] / j["crb_rms_mm"] < 1.6


def test_conditions_are_applied():
    cfg = mc.cell_config("touches75", 4)
    assert (cfg.n_targets, cfg.n_touches, cfg.seed) == (34, 75, 4)
    assert mc.cell_config("yaw3", 0).belt_yaw_deg == 3.0
    assert mc.parse_conditions("default,yaw3") == ["default", "yaw3"]
    assert mc.parse_conditions("all") == list(mc.CONDITIONS)
    with pytest.raises(InputError):
        mc.parse_conditions("default,nope")
    with pytest.raises(InputError):
        mc.parse_methods("joint,magic")
    for name in mc.CONDITIONS:   # every condition is a valid CellConfig
        mc.cell_config(name, 0)


def test_a_failing_method_is_a_row_not_a_crash(monkeypatch):
    import studies.methods

    real = studies.methods.calibrate_method

    def fake(session, method, **kw):
        if method == "paper":
            raise InputError("the four Eq. 15 points are coplanar")
        if method == "joint-rigid":
            raise np.linalg.LinAlgError("singular")
        return real(session, method, **kw)

    monkeypatch.setattr(studies.methods, "calibrate_method", fake)
    rows = {r["method"]: r for r in mc.run_cell("default", 1, ["paper", "joint-rigid",
                                                               "traditional"], with_crb=False)}
    assert rows["paper"]["ok"] is False and "coplanar" in rows["paper"]["reason"]
    assert rows["joint-rigid"]["ok"] is False and "LinAlgError" in rows["joint-rigid"]["reason"]
    assert rows["traditional"]["ok"] is True


def test_a_cell_that_cannot_be_built_fails_every_method():
    mc.CONDITIONS["_broken"] = ("test", {"n_targets": 10, "n_touches": 50})   # > 3 per target
    try:
        rows = mc.run_cell("_broken", 0, ["joint", "paper"])
    finally:
        del mc.CONDITIONS["_broken"]
    assert [r["ok"] for r in rows] == [False, False]
    assert all(r["reason"].startswith("cell: ValueError") for r in rows)


# --- the results file -----------------------------------------------------------------------
def _fake_rows(cond, seed, methods):
    return [{"condition": cond, "group": "g", "seed": seed, "method": m, "ok": True,
             "reason": "", "mean_mm": 0.1 * (seed + 1), "n_heldout": 10} for m in methods]


def test_csv_store_appends_resumes_and_drops_a_cut_line(tmp_path):
    path = tmp_path / "r.csv"
    store = mc.ResultStore(path)
    store.append(_fake_rows("default", 0, ["joint", "paper"]))
    store.append(_fake_rows("default", 1, ["joint", "paper"]))
    store.close()
    # a crash in the middle of a line
    with open(path, "a", encoding="utf-8") as fh:
        fh.write("default,g,2,joint,tr")
    store = mc.ResultStore(path)
    assert store.done() == {("default", 0, "joint"), ("default", 0, "paper"),
                            ("default", 1, "joint"), ("default", 1, "paper")}
    tasks = mc.plan(["default"], [0, 1, 2], ["joint", "paper", "traditional"], store.done())
    assert tasks == [("default", 0, ["traditional"]), ("default", 1, ["traditional"]),
                     ("default", 2, ["joint", "paper", "traditional"])]
    store.append(_fake_rows("default", 2, ["joint"]))
    store.close()
    rows = _read_csv(path)
    assert len(rows) == 5 and rows[-1]["seed"] == "2"
    assert open(path, encoding="utf-8").read().count("condition,group") == 1
    df = mc.read_results(path)
    assert df["ok"].dtype == bool and len(df) == 5


def test_csv_store_refuses_foreign_columns(tmp_path):
    path = tmp_path / "r.csv"
    path.write_text("a,b\n1,2\n")
    with pytest.raises(InputError):
        mc.ResultStore(path)


def test_parquet_store_parts(tmp_path):
    path = tmp_path / "r.parquet"
    store = mc.ResultStore(path, parquet_every=2)
    store.append(_fake_rows("default", 0, ["joint"]))
    assert store.done() == set()            # buffered, not yet a part
    store.append(_fake_rows("default", 1, ["joint"]))
    assert len(list(path.glob("part-*.parquet"))) == 1
    store.append(_fake_rows("yaw3", 0, ["joint"]))
    store.close()
    assert len(list(path.glob("part-*.parquet"))) == 2
    assert mc.ResultStore(path).done() == {("default", 0, "joint"), ("default", 1, "joint"),
                                           ("yaw3", 0, "joint")}
    df = mc.read_results(path)
    assert len(df) == 3 and df["ok"].all()


# --- the study on a 2-worker LocalCluster -----------------------------------------------------
@pytest.fixture(scope="module")
def client():
    c, cluster = mc.start_client(workers=2)
    yield c
    c.close()
    cluster.close()


def test_workers_run_single_threaded_blas(client):
    env = mc.check_worker_env(client)
    assert len(env) == 2
    assert set(env.values()) == {"1"}


def test_tiny_study_streams_resumes_and_makes_figures(client, tmp_path):
    out = tmp_path / "results.csv"
    methods = ["joint", "paper-lsq"]
    # first run: 2 of the 4 cells, then "a crash": the last row is cut in half
    s1 = mc.run_study(out, ["default", "yaw3"], [0], methods, client=client, progress=False)
    assert s1["cells_run"] == 2 and s1["task_errors"] == []
    text = out.read_text(encoding="utf-8")
    out.write_text(text[: text.rstrip("\n").rfind("\n") + 1 + 15], encoding="utf-8")
    # restart with the full plan: 2 new cells + the one row lost in the cut
    s2 = mc.run_study(out, ["default", "yaw3"], [0, 1], methods, client=client, progress=False)
    assert s2["cells_run"] == 3 and s2["cells_skipped"] == 1
    rows = _read_csv(out)
    keys = [(r["condition"], r["seed"], r["method"]) for r in rows]
    assert len(keys) == len(set(keys)) == 8
    assert all(r["ok"] == "true" for r in rows)
    assert len({r["worker_pid"] for r in rows}) == 2          # both workers did cells
    for r in rows:
        assert float(r["mean_mm"]) > 0 and float(r["fit_s"]) >= 0
        if r["method"] == "joint":
            assert 0.5 <= float(r["coverage_u95"]) <= 1.0 and float(r["crb_rms_mm"]) > 0
        else:
            assert r["coverage_u95"] == ""
    # third run: nothing left, no new rows
    s3 = mc.run_study(out, ["default", "yaw3"], [0, 1], methods, client=client, progress=False)
    assert s3["cells_run"] == 0 and s3["cells_skipped"] == 4
    assert len(_read_csv(out)) == 8

    from calib.cli import main
    fig_dir = tmp_path / "figs"
    assert main(["study", "figures", str(out), "-o", str(fig_dir)]) == 0
    pngs = sorted(p.name for p in fig_dir.glob("*.png"))
    for name in ("error_vs_belt_position.png", "error_vs_misalignment.png",
                 "joint_vs_cramer_rao.png", "u95_coverage.png", "fit_time.png"):
        assert name in pngs
        assert (fig_dir / name).stat().st_size > 10_000
    assert "| joint |" in (fig_dir / "tables.md").read_text(encoding="utf-8")


# --- the command line -----------------------------------------------------------------------
def test_cli_help_and_bad_input(capsys, tmp_path):
    from calib.cli import main
    with pytest.raises(SystemExit) as exc:
        main(["study", "montecarlo", "--help"])
    assert exc.value.code == 0
    assert "--scheduler" in capsys.readouterr().out
    code = main(["study", "montecarlo", "-o", str(tmp_path / "x.csv"), "--conditions", "bogus"])
    assert code == 2
    assert "bogus" in capsys.readouterr().err
    assert main(["study", "figures", str(tmp_path / "missing.csv"), "-o", str(tmp_path)]) == 2
    assert not (tmp_path / "x.csv").exists()


def test_cli_runs_a_study_in_a_subprocess(tmp_path, capsys):
    """The installed command end to end on its own LocalCluster (as a user runs it); run again,
    the same command line (in this process: nothing to do, no cluster) says it is done."""
    import subprocess
    import sys

    from calib.cli import main
    out = tmp_path / "r.csv"
    args = ["study", "montecarlo", "-o", str(out), "--conditions", "default", "--seeds", "2",
            "--methods", "traditional,joint", "--workers", "2", "--no-progress", "--no-crb"]
    p = subprocess.run([sys.executable, "-m", "calib.cli", *args], capture_output=True, text=True,
                       timeout=240, env=dict(os.environ))
    assert p.returncode == 0, p.stderr[-2000:]
    assert "| joint |" in p.stdout and "| traditional |" in p.stdout
    assert len(_read_csv(out)) == 4
    assert main(args) == 0 and "0 cells run, 2 already done" in capsys.readouterr().out
    assert len(_read_csv(out)) == 4


def test_study_on_an_existing_scheduler_address(client, tmp_path):
    """`--scheduler ADDRESS`: the same code against a running cluster (here the fixture's)."""
    from calib.cli import main
    address = client.scheduler.address
    out = tmp_path / "r.csv"
    assert main(["study", "montecarlo", "-o", str(out), "--scheduler", address,
                 "--conditions", "touch0.5", "--seeds", "2", "--methods", "paper,joint",
                 "--no-progress", "--no-crb"]) == 0
    rows = _read_csv(out)
    assert sorted((r["seed"], r["method"]) for r in rows) == [
        ("0", "joint"), ("0", "paper"), ("1", "joint"), ("1", "paper")]
    assert all(r["touch_noise_mm"] == "0.5" for r in rows)
    assert len(client.scheduler_info()["workers"]) == 2     # the cluster is still up
