"""Tests for ``studies.table1`` (Table 1 of Shang et al. 2020, docs/spec.md §8/§9)."""
from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from studies.cli import study as study_cli
from studies import table1

# docs/spec.md §8: recomputed from the printed coordinates (mm)
SPEC_COMPREHENSIVE_MM = [0.0, 1.757, 3.122, 3.338, 3.839]
SPEC_TRADITIONAL_LAST_MM = 13.211
PRINTED_TRADITIONAL_LAST_MM = 13.841


@pytest.fixture(scope="module")
def result():
    return table1.compute_table1()


def test_recomputed_columns_match_spec(result):
    comp = [r["comprehensive_error_mm"] for r in result["rows"]]
    trad = [r["traditional_error_mm"] for r in result["rows"]]
    assert comp == pytest.approx(SPEC_COMPREHENSIVE_MM, abs=1e-3)
    assert trad[-1] == pytest.approx(SPEC_TRADITIONAL_LAST_MM, abs=1e-3)
    # rows 1-4 of the traditional column agree with the printed values
    printed = [r["printed_traditional_error_mm"] for r in result["rows"]]
    assert trad[:4] == pytest.approx(printed[:4], abs=1e-3)


def test_errors_are_computed_from_the_data(tmp_path):
    """Leaving row 5's traditional z as printed (+890.267) must change the recomputed error."""
    data = table1.load_table1()
    data["rows"][4]["traditional_mm"][2] = 890.267
    path = tmp_path / "table1.json"
    path.write_text(json.dumps(data))
    trad_last_mm = table1.compute_table1(path)["rows"][4]["traditional_error_mm"]
    assert trad_last_mm == pytest.approx(1781.7, abs=0.5)


def test_row5_discrepancy_note(result):
    row5 = [n for n in result["notes"] if n.startswith("Row 5 traditional error")]
    assert len(row5) == 1
    assert "13.211" in row5[0] and "13.841" in row5[0]
    # no discrepancy note for rows that agree within rounding
    assert not any(n.startswith(f"Row {i} ") and "error:" in n for i in (1, 2, 3, 4)
                   for n in result["notes"])


def test_notes_mention_restored_sign_and_text_conflict(result):
    text = " ".join(result["notes"])
    assert "890.267" in text and "restored" in text
    assert "130.944" in text and "423.932" in text and "433.932" in text


def test_json_keys_exact(result, capsys):
    assert study_cli.run_table1(argparse.Namespace(json=True)) == 0
    out = json.loads(capsys.readouterr().out)
    assert set(out) == {"rows", "notes", "lsq_fit"}
    assert len(out["rows"]) == 5
    for row in out["rows"]:
        assert list(row) == list(table1.ROW_KEYS)
    assert [r["serial"] for r in out["rows"]] == [1, 2, 3, 4, 5]
    assert all(isinstance(n, str) for n in out["notes"])


def test_lsq_fit(result):
    fit = result["lsq_fit"]
    assert "not in the paper" in fit["label"]
    d = np.asarray(fit["direction"])
    assert np.linalg.norm(d) == pytest.approx(1.0, abs=1e-12)
    loo = np.asarray(fit["leave_one_out_error_mm"])
    ins = np.asarray(fit["in_sample_error_mm"])
    assert loo.shape == ins.shape == (5,)
    assert np.all(np.isfinite(loo)) and np.all(np.isfinite(ins))
    assert loo.mean() >= ins.mean()
    assert fit["leave_one_out_max_error_mm"] == pytest.approx(loo.max())
    assert fit["step_minus_nominal_mm"] == pytest.approx(fit["step_mm"] - 150.0)
    # belt runs almost along robot +x: small angle, a few mm short of the stated 150 mm step
    assert 0.0 < fit["angle_to_robot_x_deg"] < 5.0
    assert 140.0 < fit["step_mm"] < 150.0


def test_fit_recovers_exact_line():
    """On noise-free equal steps the fit returns the true start, step and direction."""
    d = np.array([3.0, 4.0, 0.0]) / 5.0
    start = np.array([-100.0, 200.0, -890.0])
    pts = [start + k * 150.0 * d for k in range(5)]
    fit = table1.fit_equal_steps(range(5), pts)
    assert fit["step_mm"] == pytest.approx(150.0)
    assert fit["direction"] == pytest.approx(d)
    assert fit["start_mm"] == pytest.approx(start)
    assert max(table1.lsq_fit(pts)["leave_one_out_error_mm"]) < 1e-9


def test_cli_hook_and_text(capsys):
    parser = argparse.ArgumentParser(prog="sortcal")
    study = parser.add_subparsers(dest="study").add_parser("study").add_subparsers(dest="name")
    study_cli.add_parser(study)
    args = parser.parse_args(["study", "table1"])
    assert args.func(args) == 0
    text = capsys.readouterr().out
    assert "13.2109" in text and "13.841" in text and "not in the paper" in text
    assert parser.parse_args(["study", "table1", "--json"]).json is True
