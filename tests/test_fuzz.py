"""Fuzzing every input surface of the command line (issue 11).

Mutations of real files written by ``sortcal simulate`` and ``sortcal simulate-stream`` over the
five file surfaces (session JSON, session CSV directory, predict CSV, stream CSV, calibration
JSON) and the command-line arguments; hypothesis drives single hostile values. Every case must
end with exit status 0, 2 or 3, without a traceback, without hanging, and without a half-written
output (see ``tests/fuzzing.py``).

The fast profile runs in the default suite. The long one (``-m slow``, ≥ 3,000 cases) prints its
figures and, with ``SORTCAL_FUZZ_REPORT=FILE``, writes them as JSON (docs/benchmarks.md).
``SORTCAL_FUZZ_CASES=N`` sets the long profile's cases per surface (default 560).
"""
import json
import os
import random
import subprocess
import sys
import time

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from tests.fuzzing import SURFACES, Fuzzer, Tally, make_seeds, run_cli

FAST_CASES = {"session_json": 25, "session_csv": 20, "predict_csv": 25, "stream_csv": 20,
              "calibration_json": 25, "cli_args": 25}


@pytest.fixture(scope="module")
def fuzzer(tmp_path_factory):
    root = tmp_path_factory.mktemp("fuzz")
    return Fuzzer(make_seeds(root / "seeds"), root / "work", timeout_s=30)


def _run(fuzzer, surface, n, salt="fast") -> Tally:
    tally = Tally()
    for i in range(n):
        tally.add(fuzzer.case(surface, random.Random(f"{salt}-{surface}-{i}")))
    return tally


def _explain(tally: Tally) -> str:
    lines = []
    for f in tally.failures[:3]:
        lines.append(f"argv {f.argv}: status {f.status} hang {f.hang} half {f.half_written}\n"
                     f"{(f.traceback or '')[-1500:]}")
    return "\n\n".join(lines)


@pytest.mark.parametrize("surface", SURFACES)
def test_fast_profile(fuzzer, surface):
    tally = _run(fuzzer, surface, FAST_CASES[surface])
    assert not tally.failures, _explain(tally)
    # the mutations must reach the readers' refusals, not only pass through
    assert tally.status[2] >= 1, tally.summary()


def _put(doc, path, value):
    node = doc
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value


HOSTILE = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(),
                    st.text(max_size=12), st.lists(st.floats(), max_size=4),
                    st.lists(st.integers(), max_size=4), st.dictionaries(st.text(max_size=3),
                                                                         st.integers(), max_size=2))
SESSION_SLOTS = [("observations", 0, "encoder"), ("observations", 1, "joints_deg"),
                 ("observations", 1, "tcp"), ("observations", 0, "pixel"), ("observations", 2, "height"),
                 ("observations", 3, "target"), ("robot", "nominal", "upper_arm"),
                 ("robot", "nominal", "joint_offset_deg"), ("camera", "dist"), ("camera", "K"),
                 ("encoder", "bits"), ("robot", "joint_limits_deg"), ("units", "length")]
CAL_SLOTS = [("belt_to_robot",), ("belt_to_robot", 0), ("camera_to_belt", 1, 2),
             ("encoder_scale_mm_per_count",), ("covariance", "names", 0), ("covariance", "matrix", 0),
             ("residuals",), ("residuals", "sigma2_hat"), ("robot", "calibrated", "upper_arm"),
             ("robot", "calibrated", "joint_offset_deg"), ("runtime",), ("noise", "pixel_px"),
             ("camera", "image_size")]


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(slot=st.sampled_from(SESSION_SLOTS), value=HOSTILE)
def test_hypothesis_session_values(fuzzer, slot, value):
    doc = json.loads(json.dumps(fuzzer.seeds["session"]))
    _put(doc, slot, value)
    path = fuzzer.inp / "hyp-session.json"
    path.write_text(json.dumps(doc, allow_nan=True))
    status, tb, hung, err = run_cli(["check", path])
    assert tb is None and not hung and status in (0, 2), (slot, value, err, tb)


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(slot=st.sampled_from(CAL_SLOTS), value=HOSTILE)
def test_hypothesis_calibration_values(fuzzer, slot, value):
    doc = json.loads(json.dumps(fuzzer.seeds["cal_joint"]))
    try:
        _put(doc, slot, value)
    except (KeyError, IndexError, TypeError):
        return
    path = fuzzer.inp / "hyp-cal.json"
    path.write_text(json.dumps(doc, allow_nan=True))
    status, tb, hung, err = run_cli(["predict", path, fuzzer.seeds["cell"] / "sightings.csv"])
    assert tb is None and not hung and status in (0, 2, 3), (slot, value, err, tb)


@settings(max_examples=40, deadline=None, suppress_health_check=list(HealthCheck))
@given(column=st.sampled_from(["id", "encoder_seen", "encoder_now", "height", "u", "v"]),
       text=st.one_of(st.text(max_size=30), st.integers().map(str), st.floats().map(repr)))
def test_hypothesis_predict_cells(fuzzer, column, text):
    lines = fuzzer.seeds["sightings"].decode().splitlines()
    header = lines[0].split(",")
    fields = lines[1].split(",")
    for bad in (",", "\n", "\r", '"'):
        text = text.replace(bad, " ")
    fields[header.index(column)] = text
    path = fuzzer.inp / "hyp-rows.csv"
    path.write_text("\n".join([lines[0], ",".join(fields)]) + "\n")
    status, tb, hung, err = run_cli(["predict", fuzzer.seeds["cell"] / "cal-joint.json", path])
    assert tb is None and not hung and status in (0, 2), (column, text, err, tb)


def test_subprocess_cases_have_no_traceback(fuzzer):
    """A few cases through a real process: stderr, exit status and the broken pipe as users see them."""
    cell = fuzzer.seeds["cell"]
    bad = fuzzer.inp / "deep.json"
    bad.write_text("[" * 100_000)
    cases = [(["check", bad], 2), (["calibrate", cell / "session.json", "-o",
                                    fuzzer.work / "nope" / "cal.json"], 2),
             (["predict", cell / "cal-joint.json", cell / "sightings.csv", "-o", "/proc/nope/p.csv"], 2),
             (["simulate", "-o", fuzzer.work / "sim10", "--targets", "10"], 0)]
    for argv, want in cases:
        r = subprocess.run([sys.executable, "-m", "calib.cli", *map(str, argv)], capture_output=True,
                           text=True, timeout=120)
        assert r.returncode == want and "Traceback" not in r.stderr, (argv, r.returncode, r.stderr)
    assert "error:" in r.stderr or want == 0


@pytest.mark.slow
def test_long_profile(fuzzer):
    """≥ 3,000 cases over the five file surfaces (plus command lines); figures for the docs."""
    n = int(os.environ.get("SORTCAL_FUZZ_CASES", "560"))
    total, t0 = Tally(), time.perf_counter()
    for surface in SURFACES:
        part = _run(fuzzer, surface, n if surface != "cli_args" else max(n // 2, 1), salt="long")
        total.cases.update(part.cases)
        total.status.update(part.status)
        total.failures += part.failures
    summary = total.summary()
    summary["seconds"] = round(time.perf_counter() - t0, 1)
    summary["file_surface_cases"] = sum(v for k, v in total.cases.items() if k != "cli_args")
    summary["failures"] = [{"surface": f.surface, "argv": f.argv, "status": f.status, "hang": f.hang,
                            "half_written": f.half_written,
                            "traceback_tail": (f.traceback or "").strip().splitlines()[-1:]}
                           for f in total.failures]
    print(json.dumps(summary, indent=1))
    if os.environ.get("SORTCAL_FUZZ_REPORT"):
        with open(os.environ["SORTCAL_FUZZ_REPORT"], "w") as fh:
            json.dump(summary, fh, indent=1)
    assert summary["file_surface_cases"] >= 5 * n
    assert not total.failures, _explain(total)
