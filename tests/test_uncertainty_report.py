"""``sortcal uncertainty``: CLI, report contents, a real-browser render, and the slow benches."""
from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import tempfile

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import pytest

from calib.cli import main
from calib.uncertainty.report import PLOTS


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    d = tmp_path_factory.mktemp("unc")
    from studies.cell import make_cell
    cell = make_cell(seed=11, n_targets=12, n_touches=26, n_validation=10)
    (d / "session.json").write_text(json.dumps(cell.session))
    assert main(["calibrate", str(d / "session.json"), "-o", str(d / "cal.json"), "--quiet"]) == 0
    rc = main(["uncertainty", str(d / "session.json"), str(d / "cal.json"), "--report",
               str(d / "rep"), "--quiet", "--max-mcmc-seconds", "15", "--map-step-mm", "40"])
    assert rc == 0
    return d


def test_summary_json_has_the_verdict_and_every_section(report):
    s = json.loads((report / "rep" / "summary.json").read_text())
    v = s["verdict"]
    assert re.match(r"95 % of grasps within \d+\.\d\d mm over the workspace", v["headline"])
    assert v["worst_u95_mm"] > 0 and set(v["per_height_mm"]) == {"0", "75", "150"}
    assert len(s["parameters"]) == 25 and all("mcmc_95" in p for p in s["parameters"])
    assert s["mcmc"]["n_steps"] > 0 and isinstance(s["mcmc"]["converged"], bool)
    if not s["mcmc"]["converged"]:
        assert "NOT converged" in s["mcmc_text"]
    assert len(s["next_best"]["touches"]) == 5
    after = [t["worst_u95_mm_after"] for t in s["next_best"]["touches"]]
    assert all(a <= b + 1e-12 for a, b in zip(after[1:], after[:-1], strict=False))
    assert {"joint", "paper-lsq"} <= set(s["paper_comparison"]["methods"])


def test_html_is_self_contained_with_every_plot(report):
    page = (report / "rep" / "index.html").read_text()
    assert page.index("id='verdict'") < page.index("id='parameters'") < page.index("id='maps'")
    for key in PLOTS:
        assert re.search(rf"id='plot-{key}' alt='[^']*' src='data:image/png;base64,[A-Za-z0-9+/=]{{2000,}}'",
                         page), key
    assert "http://" not in page and "https://" not in page   # nothing fetched


@pytest.mark.skipif(shutil.which("chromium") is None, reason="headless Chromium not installed")
def test_html_renders_in_headless_chromium(report):
    """A real browser renders the page; every plot decodes (naturalWidth > 0)."""
    page = report / "rep" / "index.html"
    probe = report / "rep" / "probe.html"
    probe.write_text(page.read_text().replace(
        "</body>", "<script>window.onload=function(){var n=0,i=document.images;for(var k=0;k<"
        "i.length;k++){if(i[k].naturalWidth>0)n++;}document.title='IMAGES_OK_'+n+'_OF_'+i.length;"
        "}</script></body>"))
    prof = tempfile.mkdtemp()
    flags = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
             "--disable-background-networking", "--disable-component-update", "--disable-sync",
             f"--user-data-dir={prof}"]
    dom = subprocess.run(["chromium", *flags, "--dump-dom", f"file://{probe}"],
                         capture_output=True, text=True, timeout=120)
    m = re.search(r"IMAGES_OK_(\d+)_OF_(\d+)", dom.stdout)
    assert m, dom.stderr[-500:]
    assert int(m.group(1)) == int(m.group(2)) == len(PLOTS)
    shot = report / "rep" / "out.png"
    subprocess.run(["chromium", *flags, f"--screenshot={shot}", "--window-size=1200,3000",
                    f"file://{page}"], capture_output=True, timeout=120)
    assert shot.exists() and shot.stat().st_size > 50_000
    shutil.rmtree(prof, ignore_errors=True)


def test_non_joint_calibration_is_refused_with_exit_2(report, capsys):
    d = report
    assert main(["calibrate", str(d / "session.json"), "-o", str(d / "paper.json"),
                 "--method", "paper-lsq", "--quiet"]) == 0
    rc = main(["uncertainty", str(d / "session.json"), str(d / "paper.json"), "--report",
               str(d / "rep2"), "--quiet"])
    assert rc == 2
    assert "joint calibration" in capsys.readouterr().err


def test_help_exits_cleanly():
    p = subprocess.run([sys.executable, "-m", "calib.cli", "uncertainty", "--help"],
                       capture_output=True, text=True)
    assert p.returncode == 0 and "--report" in p.stdout


# --- the long benchmarks -----------------------------------------------------------------
@pytest.mark.slow
def test_coverage_over_100_cells_is_calibrated():
    from studies.bench.uncertainty import run_coverage
    c = run_coverage(100, 0, workers=2)
    assert 0.93 <= c["laplace_coverage"] <= 0.97, c["laplace_coverage"]


@pytest.mark.slow
def test_mcmc_coverage_on_a_subset():
    from studies.bench.uncertainty import run_coverage
    c = run_coverage(20, 20, workers=2)
    assert c["mcmc_converged_cells"] == 20
    assert 0.93 <= c["mcmc_coverage"] <= 0.97, c["mcmc_coverage"]


@pytest.mark.slow
def test_full_uncertainty_within_60_s():
    from studies.bench.uncertainty import run_timing
    t = run_timing(repeats=1)
    assert t["all_converged"] and t["max_wall_s"] <= 60, t


@pytest.mark.slow
def test_next_best_beats_random():
    from studies.bench.uncertainty import run_nextbest
    n = run_nextbest(10, workers=2)
    assert n["worst_u95_mm"]["nextbest"] < n["worst_u95_mm"]["random"]


def test_a_valid_bound_above_the_tolerance_is_no_go_exit_3(report, capsys, tmp_path):
    """NO-GO is not usable on the line: before, the verdict said NO-GO and the status was 0."""
    d = report
    rc = main(["uncertainty", str(d / "session.json"), str(d / "cal.json"), "--report",
               str(tmp_path / "rep"), "--quiet", "--no-mcmc", "--map-step-mm", "40",
               "--tolerance-mm", "0.01"])
    err = capsys.readouterr().err
    s = json.loads((tmp_path / "rep" / "summary.json").read_text())
    assert rc == 3 and s["verdict"]["valid"] and not s["verdict"]["go"]
    assert "NO-GO (exit 3)" in err and "0.01 mm tolerance" in err
