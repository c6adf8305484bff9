"""A new user's mistakes on the command line: every one is exit 2 naming the option (or the file,
row and field) and writes nothing, or exit 3 when the result cannot be trusted — never a
traceback, a hang or a silent run (field robustness, round 3)."""
import json
import re

import cv2
import numpy as np
import pytest

from calib.cli import main
from tests.helpers import session_doc


@pytest.fixture(scope="module")
def stream_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream")
    assert main(["simulate-stream", "-o", str(d / "s"), "--lumps", "5"]) == 0
    return d / "s"


def _refused(argv, capsys, *words):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for w in words:
        assert w in err, err
    return err


# --- calibrate: untrustworthy sessions --------------------------------------------------------

@pytest.fixture(scope="module")
def two_counters(tmp_path_factory):
    """A default cell whose touch readings are 4× the sightings' (a quadrature ×4 counter on
    the pendant side, the camera on the ×1 one)."""
    from studies.cell import make_cell
    doc = make_cell(seed=0).session
    base = min(o["encoder"] for o in doc["observations"])
    for o in doc["observations"]:
        if o["type"] == "touch":
            o["encoder"] = base + (o["encoder"] - base) * 4
    session = tmp_path_factory.mktemp("two") / "s.json"
    session.write_text(json.dumps(doc))
    return session


def test_touches_read_from_another_counter_is_untrusted_not_a_traceback(two_counters, tmp_path,
                                                                         capsys):
    """The joint solver's linear algebra broke down with LinAlgError; now exit 3, nothing
    written, and the start's reason first: the encoder screen disagreed with 28 of 80."""
    out = tmp_path / "cal.json"
    assert main(["calibrate", str(two_counters), "-o", str(out), "--quiet"]) == 3
    err = capsys.readouterr().err
    assert "untrusted:" in err and "Traceback" not in err
    assert "encoder screen found" in err.splitlines()[0] and "same encoder" in err
    assert not out.exists()


def test_commission_next_on_two_counters_says_why_and_exits_3(two_counters, capsys):
    """Before: exit 0, "cannot be fitted yet" and the empty cell's first step (the fit's
    LinAlgError swallowed); calibrate refused the same session. Now exit 3 with the reasons
    and no advice on stdout (with --json: only a sortcal-error/1 object)."""
    assert main(["commission", "next", str(two_counters), "--json"]) == 3
    out, err = capsys.readouterr()
    assert json.loads(out)["exit"] == 3 and json.loads(out)["reasons"]     # round 7: JSON too
    assert main(["commission", "next", str(two_counters)]) == 3
    out, err = capsys.readouterr()
    assert out == "" and "Traceback" not in err
    assert "do not describe one cell" in err and "untrusted: the solver broke down" in err


def test_commission_serve_on_two_counters_exits_3_before_serving(two_counters, capsys):
    from calib.commission.advice import InconsistentSession
    from calib.commission.server import CommissionState
    with pytest.raises(InconsistentSession, match="same encoder"):
        CommissionState(two_counters)
    assert main(["commission", "serve", str(two_counters), "--port", "0"]) == 3
    assert "untrusted:" in capsys.readouterr().err


def test_an_impossible_start_gives_its_own_reason(tmp_path, capsys):
    """Pixels of a mirrored image (u reversed): the paper-lsq start puts the camera under the
    belt looking up, and the joint fit from it ends untrusted. Before: the fit's problems only
    (and 9 screen warnings); now its start's reason first, with what to check."""
    from studies.cell import make_cell
    doc = make_cell(seed=0).session
    width = doc["camera"]["image_size"][0]
    for o in doc["observations"]:
        if o["type"] == "sight":
            o["pixel"] = [width - o["pixel"][0], o["pixel"][1]]
    session, out = tmp_path / "s.json", tmp_path / "cal.json"
    session.write_text(json.dumps(doc))
    assert main(["calibrate", str(session), "-o", str(out), "--quiet"]) == 3
    first = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("untrusted:")][0]
    assert "paper-lsq" in first and "looks away" in first and "mirrored" in first
    assert not out.exists()
    assert main(["commission", "next", str(session)]) == 3
    assert "mirrored" in capsys.readouterr().err


@pytest.fixture(scope="module")
def small_session(tmp_path_factory):
    """4 targets, 6 touches: fittable, but directions not pinned down by the data yet."""
    from studies.cell import make_cell
    path = tmp_path_factory.mktemp("small") / "s.json"
    path.write_text(json.dumps(make_cell(seed=0, n_targets=4, n_touches=6).session))
    return path


def test_commission_is_not_done_while_calibrate_would_refuse(small_session, tmp_path, capsys):
    """--tolerance 50 on a fit with unidentified directions: before, "done … run sortcal
    calibrate", which then refused the session (exit 3). Now a next step, saying why."""
    assert main(["commission", "next", str(small_session), "--tolerance", "50", "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["status"] == "continue" and "would not trust the fit yet" in doc["why"]
    assert main(["calibrate", str(small_session), "-o", str(tmp_path / "c.json"), "--quiet"]) == 3


def test_the_page_does_not_offer_a_calibration_calibrate_would_refuse(small_session, tmp_path):
    """Before: /download/calibration.json answered 200 with it; now 409 with the reasons."""
    pytest.importorskip("flask")
    import shutil

    from calib.commission.server import CommissionState, create_app
    path = tmp_path / "s.json"
    shutil.copy(small_session, path)
    client = create_app(CommissionState(path)).test_client()
    r = client.get("/download/calibration.json")
    assert r.status_code == 409 and "not identified by the data" in r.json["error"]


def test_advice_before_a_fit_says_why_it_cannot_fit(tmp_path, capsys):
    doc = session_doc()
    doc["observations"] = []
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    assert main(["commission", "next", str(path), "--json"]) == 0
    why = json.loads(capsys.readouterr().out)["why"]
    assert "0 target(s) both sighted and touched, the fit needs 4" in why


def test_solver_breakdown_is_exit_3(tmp_path, capsys, monkeypatch):
    import calib.joint

    def broken(*a, **k):
        raise np.linalg.LinAlgError("SVD did not converge")
    monkeypatch.setattr(calib.joint, "solve_joint", broken)      # the fit calibrate runs
    session = tmp_path / "s.json"
    session.write_text(json.dumps(session_doc()))
    assert main(["calibrate", str(session), "-o", str(tmp_path / "c.json")]) == 3
    err = capsys.readouterr().err
    assert "untrusted: the solver broke down numerically" in err
    assert not (tmp_path / "c.json").exists()


def test_calibration_without_sightings_says_it_has_no_camera(tmp_path, capsys):
    doc = session_doc()
    doc["observations"] = [o for o in doc["observations"] if o["type"] == "touch"]
    session = tmp_path / "s.json"
    session.write_text(json.dumps(doc))
    assert main(["calibrate", str(session), "-o", str(tmp_path / "c.json"), "--quiet",
                 "--method", "paper-lsq"]) == 0
    assert "no camera_to_belt" in capsys.readouterr().err


# --- detect and train-classifier ------------------------------------------------------------

def test_detect_refuses_tiny_images_and_nan_min_area(tmp_path, capsys):
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.full((3, 3), 100, np.uint8))
    out = tmp_path / "d.jsonl"
    _refused(["detect", str(tiny), "--belt-image", str(tiny), "-o", str(out)], capsys,
             "tiny.png", "too small")
    grey = tmp_path / "g.png"
    cv2.imwrite(str(grey), np.full((64, 64), 100, np.uint8))
    _refused(["detect", str(grey), "--min-area", "nan", "-o", str(out)], capsys, "--min-area")
    assert not out.exists()


def test_detect_names_the_field_of_a_broken_model(tmp_path, capsys):
    from perception.classify import DEFAULT_MODEL_PATH
    model = json.loads(DEFAULT_MODEL_PATH.read_text())
    grey = tmp_path / "g.png"
    cv2.imwrite(str(grey), np.full((64, 64), 100, np.uint8))
    cases = {"list": ([1, 2], "expected a JSON object"),
             "means": ({**model, "means": "0"}, "field 'means'"),
             "cov": ({**model, "covariances": [[[0.0] * 6] * 6] * 2}, "field 'covariances'"),
             "ood": ({**model, "ood": {**model["ood"], "quantile": 2}}, "field 'ood.quantile'")}
    for name, (doc, words) in cases.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps(doc))
        _refused(["detect", str(grey), "--classifier", str(path)], capsys, f"{name}.json", words)
    bom = tmp_path / "bom.json"
    bom.write_bytes(b"\xef\xbb\xbf" + json.dumps(model).encode())
    assert main(["detect", str(grey), "--classifier", str(bom)]) == 0


def test_classes_file_with_a_class_twice_is_refused(tmp_path):
    from calib.errors import InputError
    from perception.training import read_classes
    path = tmp_path / "classes.json"
    path.write_text('{"coal": [128, 0, 0], "coal": [0, 128, 0], "gangue": [0, 0, 128]}')
    with pytest.raises(InputError, match="'coal' appears twice"):
        read_classes(str(path))
    path.write_bytes(b"\xef\xbb\xbf" + b'{"coal": [128, 0, 0], "gangue": [0, 128, 0]}')
    assert read_classes(str(path)) == {"coal": (128, 0, 0), "gangue": (0, 128, 0)}


def test_training_refuses_16_bit_files_and_warns_on_foreign_paint(tmp_path, caplog):
    from calib.errors import InputError
    from perception.training import _read, _warn_foreign_paint
    p = tmp_path / "i16.png"
    cv2.imwrite(str(p), np.full((8, 8), 30000, np.uint16))
    with pytest.raises(InputError, match="8-bit"):
        _read(p)
    mask = np.zeros((20, 20, 3), np.uint8)
    mask[5:10, 5:10] = (128, 0, 0)          # BGR of RGB (0, 0, 128): colours given as BGR
    _warn_foreign_paint(mask, p, {"coal": (128, 0, 0), "gangue": (0, 128, 0)})
    assert "no class colour" in caplog.text and "(0, 0, 128)" in caplog.text


# --- replay's line options, controller-sim, run ---------------------------------------------

def test_replay_line_options(stream_dir, tmp_path, capsys):
    cal, stream = str(stream_dir / "calibration.json"), str(stream_dir / "stream.csv")
    out, picks = tmp_path / "t.csv", tmp_path / "p.csv"
    _refused(["replay", cal, stream, "-o", str(out), "--picks", str(picks), "--robots", "1000"],
             capsys, "--robots")
    _refused(["replay", cal, stream, "-o", str(out), "--picks", str(picks), "--spacing-mm", "inf"],
             capsys, "--spacing-mm")
    _refused(["replay", cal, stream, "-o", str(out), "--robots", "2"], capsys, "--robots",
             "needs --picks")
    assert not out.exists() and not picks.exists()


def test_controller_sim_options(stream_dir, tmp_path, capsys):
    base = ["controller-sim", "--listen", "tcp://127.0.0.1:0", "--cell",
            str(stream_dir / "calibration.json")]
    _refused(base + ["--tolerance-mm", "nan"], capsys, "--tolerance-mm")
    _refused(base + ["--ack-delay-ms", "inf"], capsys, "--ack-delay-ms")
    belt = tmp_path / "belt.csv"
    belt.write_text("t_s,travel_mm,encoder\n0,0,10\n0.1,abc,20\n")
    _refused(base + ["--belt", str(belt)], capsys, "belt.csv, row 2, field 'travel_mm'")
    belt.write_text("t_s,travel_mm,encoder\n1,0,10\n0.5,1,20\n")
    _refused(base + ["--belt", str(belt)], capsys, "row 2, field 't_s'")
    _refused(["controller-sim", "--listen", "opc.tcp://127.0.0.1:0", "--cell",
              str(stream_dir / "calibration.json"), "--pki", str(tmp_path / "none")], capsys,
             "--pki", "not a directory")


def test_run_options(stream_dir, tmp_path, capsys):
    base = ["run", "--calibration", str(stream_dir / "calibration.json"), "--source",
            str(stream_dir / "stream.csv"), "--controller", "tcp://127.0.0.1:9"]
    _refused(base + ["--fps", "inf"], capsys, "--fps")
    _refused(base + ["--status-every-s", "0"], capsys, "--status-every-s")
    _refused(base + ["--status-http", "127.0.0.1:99999"], capsys, "--status-http", "99999")
    _refused(base + ["--log", str(tmp_path / "no" / "run.jsonl")], capsys, "--log")
    _refused(base + ["--log", str(tmp_path)], capsys, "--log", "is a directory")
    _refused(base + ["--pki", str(tmp_path)], capsys, "--pki", "opc.tcp")
    _refused(base + ["--encoder-csv", str(tmp_path / "e.csv")], capsys, "--encoder-csv")


def test_run_that_never_reached_the_controller_is_exit_3(capsys):
    from runtime.cli import never_reached
    assert never_reached({"targets": 7, "link": {"connects": 0}}, "tcp://127.0.0.1:9") == 3
    assert "never reached" in capsys.readouterr().err
    assert never_reached({"targets": 7, "link": {"connects": 1}}, "tcp://x:1") == 0
    assert never_reached({"targets": 0, "link": {"connects": 0}}, "tcp://x:1") == 0


# --- uncertainty and study ------------------------------------------------------------------

@pytest.mark.parametrize("option", [["--touches", "100000"], ["--map-step-mm", "0.001"],
                                    ["--heights", "nan"], ["--belt-y", "5", "5"]])
def test_uncertainty_options(tmp_path, capsys, option):
    session = tmp_path / "s.json"
    session.write_text(json.dumps(session_doc()))
    cal = tmp_path / "cal.json"
    cal.write_text("{}")                      # never read: the options are checked first
    _refused(["uncertainty", str(session), str(cal), "--report", str(tmp_path / "r")] + option,
             capsys, option[0])
    assert not (tmp_path / "r").exists()


def test_study_score_and_figures_name_an_unreadable_file(tmp_path, capsys):
    junk = tmp_path / "junk.csv"
    junk.write_bytes(b"\x84\x00\xff garbage")
    _refused(["study", "figures", str(junk), "-o", str(tmp_path / "f")], capsys, "junk.csv")


def test_empty_target_id_is_refused_in_json_as_in_csv(tmp_path, capsys):
    doc = session_doc()
    doc["observations"][0]["target"] = "  "
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    _refused(["check", str(path)], capsys, "observation 0", "field 'target'")


def test_intrinsics_without_matplotlib_writes_nothing(tmp_path, capsys, monkeypatch):
    import sys
    from pathlib import Path
    monkeypatch.setitem(sys.modules, "matplotlib", None)     # import matplotlib → missing
    images = sorted(str(p) for p in (Path(__file__).parent / "data" / "charuco").glob("img_0*.jpg"))
    out = tmp_path / "camera.json"
    assert main(["intrinsics", *images, "--board", "charuco", "--squares", "5", "7",
                 "--square-mm", "40", "--marker-mm", "20", "--dictionary", "DICT_6X6_250",
                 "-o", str(out)]) == 2
    assert "extra" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.parametrize("value", ["touch_heights_mm=0", "belt_yaw_deg=\"x\"", "encoder_wrap=1"])
def test_simulate_set_needs_the_figures_kind(tmp_path, capsys, value):
    _refused(["simulate", "-o", str(tmp_path / "sim"), "--set", value], capsys, "--set",
             value.split("=")[0], "must be")
    assert not (tmp_path / "sim").exists()


def test_belt_background_learn_names_a_too_small_frame():
    from perception.background import BeltBackground
    with pytest.raises(ValueError, match="small|at least"):
        BeltBackground.learn([np.full((7, 7), 100, np.uint8)])


@pytest.mark.parametrize("size", [(7, 7), (7, 200), (200, 7)])
def test_detect_refuses_belt_frames_the_background_cannot_learn(tmp_path, capsys, size):
    """The CLI guard in front of BeltBackground.learn: a 7 px side is refused, exit 2."""
    img = tmp_path / "b.png"
    cv2.imwrite(str(img), np.full(size, 100, np.uint8))
    _refused(["detect", str(img), "--belt-image", str(img)], capsys, "b.png", "too small")


@pytest.mark.parametrize("argv, words", [
    (["--encoder", "pushed", "--push-period-ms", "inf"], "expected a finite number"),   # round 10
    (["--encoder", "pushed", "--push-period-ms", "1e-6"], "[1, 1000]"),
    (["--encoder", "pushed", "--push-period-ms", "1e9"], "[1, 1000]"),
    (["--push-period-ms", "20"], "only with --encoder pushed"),
    (["--encoder", "controller", "--push-period-ms", "20"], "only with --encoder pushed")])
def test_run_push_period(stream_dir, capsys, argv, words):
    """Before: inf passed the '> 0' check, the link's hello (allow_nan=False JSON) raised in its
    thread, nothing was planned and the run ended exit 0; 1e-6 ms made the controller spin; and
    --push-period-ms without --encoder pushed was silently ignored. Now exit 2 before connecting."""
    base = ["run", "--calibration", str(stream_dir / "calibration.json"), "--source",
            str(stream_dir / "stream.csv"), "--controller", "tcp://127.0.0.1:9"]
    _refused(base + argv, capsys, "--push-period-ms", words)


def test_run_without_a_usable_reading_is_exit_3(capsys):
    """--encoder pushed against a controller that pushes nothing: 0 targets, exit 0 before."""
    from runtime.cli import no_readings
    counts = {"reads": 168, "used": 0, "missing": 168, "stale": 0, "pushes": 0}
    assert no_readings({"targets": 0, "encoder_readings": counts}, "pushed") == 3
    assert "pushed no encoder reading" in capsys.readouterr().err
    assert no_readings({"encoder_readings": {**counts, "used": 3}}, "pushed") == 0
    assert no_readings({"encoder_readings": {**counts, "missing": 0, "reads": 0}}, "pushed") == 0
    assert no_readings({"targets": 5}, "stream") == 0


def test_the_link_refuses_a_push_period_that_is_not_a_finite_positive_number():
    from runtime.link.client import SorterEnd
    for bad in (float("inf"), float("nan"), 0.0, -0.02):
        with pytest.raises(ValueError, match="push_period_s"):
            SorterEnd(push_period_s=bad)
    assert SorterEnd(push_period_s=0.02).push_period_s == 0.02


@pytest.mark.parametrize("command, option, words", [
    # nan and inf: no float option takes them (round 10), refused before the range is checked
    ("next", ["--tolerance", "inf"], "expected a finite number"),
    ("next", ["--tolerance", "1e300"], "[0.01, 1000]"),
    ("next", ["--tolerance", "1e-300"], "[0.01, 1000]"),
    ("next", ["--tolerance", "nan"], "expected a finite number"),
    ("serve", ["--tolerance", "inf"], "expected a finite number"),
    ("next", ["--sightings", "0"], "[1, 9]"), ("next", ["--sightings", "-1"], "[1, 9]"),
    ("next", ["--sightings", "99999999999999999999"], "[1, 9]")])
def test_commission_options_are_checked_before_the_session(tmp_path, capsys, option, words,
                                                           command):
    """Before: --tolerance inf was 'done' at once, and --json printed "tolerance_mm": Infinity
    (not JSON); next named the field 'sightings' after reading the session. Now exit 2 naming
    the option, before the (here missing) session is read."""
    port = ["--port", "0"] if command == "serve" else []
    _refused(["commission", command, str(tmp_path / "missing.json"), *port, *option], capsys,
             f"field '{option[0]}'", words)


def test_commission_heights_minus_zero_is_the_zero_block(tmp_path, capsys):
    doc = session_doc()
    doc["observations"] = []
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    assert main(["commission", "next", str(path), "--heights", "-0", "--json"]) == 0
    assert '"height_mm": -0.0' not in capsys.readouterr().out


def _empty_session_with_layout(tmp_path, layout: dict):
    doc = session_doc()
    doc["observations"] = []
    doc["layout"] = layout
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    return path


@pytest.mark.parametrize("layout, field", [
    ({"edge_margin_mm": -5000}, "layout.edge_margin_mm"),      # exit 0: y beyond the belt
    ({"belt_z_mm": 20}, "layout.belt_z_mm"),                   # exit 3 "no part of the belt"
    ({"camera_height_mm": -1e300}, "layout.camera_height_mm"),
    ({"camera_upstream_mm": 1e300}, "layout.camera_upstream_mm"),
    ({"encoder_mm_per_count": 1e9}, "layout.encoder_mm_per_count")])   # exit 0 before
def test_commission_refuses_a_layout_no_cell_has(tmp_path, capsys, layout, field):
    path = _empty_session_with_layout(tmp_path, layout)
    _refused(["commission", "next", str(path)], capsys, "s.json", f"field '{field}'")


def test_advised_sightings_come_before_the_touches(tmp_path, capsys):
    """A camera hung over the robot (layout camera_upstream_mm ≈ 0): the advice said to sight
    the target at belt x 290 mm and then touch it at 37.5 mm, upstream, where the belt had
    already carried it past. Now every touch is downstream of the last sighting."""
    path = _empty_session_with_layout(tmp_path, {"camera_upstream_mm": 1e-9})
    assert main(["commission", "next", str(path), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert max(doc["sight_x_belt_mm"]) < min(doc["touch_x_belt_mm"])
    assert "-0.0" not in json.dumps(doc)


def test_an_entry_that_breaks_the_fit_is_not_stored(tmp_path):
    """A sighting at height 1300 mm (within the arms' reach; round 5: 5e8 mm, which the reader
    now refuses, see tests/test_field_numbers.py): the fit broke down, the LinAlgError was
    swallowed and the page went on with the empty cell's design, the entry stored. Now 422
    naming the entry, and the session file unchanged."""
    pytest.importorskip("flask")
    from calib.commission.server import CommissionState, create_app
    from studies.cell import make_cell
    path = tmp_path / "s.json"
    path.write_text(json.dumps(make_cell(seed=3, n_targets=8, n_touches=14).session))
    before = path.read_bytes()
    client = create_app(CommissionState(path)).test_client()
    r = client.post("/api/sight", json={"target": "C100", "encoder": 5, "pixel": [100, 3],
                                        "height": 1300.0})
    assert r.status_code == 422 and "with this entry" in r.json["error"]
    assert path.read_bytes() == before
    r = client.post("/api/sight", json={"target": "C100", "encoder": 5, "pixel": [100, 3],
                                        "height": 5e8})
    assert r.status_code == 400 and "field 'height'" in r.json["error"], r.json
    assert path.read_bytes() == before


@pytest.mark.parametrize("argv, words", [
    (["--seeds", "a"], "--seeds"), (["--known", "robots"], "unknown 'robots'"),
    (["--sightings", "3", "--correlation", "1"], "--correlation"),
    (["--touch-scale", "0"], "--touch-scale"), (["--pixel-scale", "nan"], "--pixel-scale"),
    (["--touches", "0"], "--touches"), (["--sightings", "0"], "--sightings")])
def test_commission_bound_options_are_usage_errors(capsys, argv, words):
    """Before: tracebacks (ValueError, KeyError after fitting a 150-touch cell, LinAlgError) or,
    for --touches 0 and --sightings 0, figures of a design that does not exist. Now exit 2."""
    from studies.bench.commission_bound import parse_args
    with pytest.raises(SystemExit) as exc:
        parse_args(argv)
    assert exc.value.code == 2 and words in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["--seeds", "0"], ["--seeds", "0", "--sightings", "0"],
                                  ["--seeds", "0", "--json", "/nonexistent-dir/x.json"]])
def test_commission_bench_options_are_usage_errors(capsys, argv):
    """Before: --seeds 0 ran no cell and ended in a RuntimeError traceback; --sightings 0 was
    dropped for the tool's default (falsy), --json in a missing folder failed after the run."""
    from studies.bench.commission import main as bench
    with pytest.raises(SystemExit) as exc:
        bench(argv)
    assert exc.value.code == 2 and "Traceback" not in capsys.readouterr().err


@pytest.mark.parametrize("option, field, words", [
    (["--port", "99999"], "--port", "[0, 65535]"),          # served on 99999 mod 65536 = 34463
    (["--pki", "PKI"], "--pki", "only with --controller"),              # silently ignored
    (["--controller", "tcp://127.0.0.1:1", "--pki", "PKI"], "--pki", "tcp:// link"),
    (["--controller", "opc.tcp://127.0.0.1:1", "--pki", "MISSING"], "--pki", "not a directory")])
def test_commission_serve_checks_port_and_controller_first(tmp_path, capsys, option, field,
                                                           words):
    """Before: each of these started serving (the page, after the session's advice)."""
    (tmp_path / "PKI").mkdir()
    option = [str(tmp_path / o) if o in ("PKI", "MISSING") else o for o in option]
    port = [] if "--port" in option else ["--port", "0"]      # an option is given once
    _refused(["commission", "serve", str(tmp_path / "missing.json"), *port, *option],
             capsys, f"field '{field}'", words)


@pytest.mark.parametrize("notes, field", [
    ("x", "commission"), ({"history": [1]}, "commission.history[0]"),
    ({"history": [{"touches": "a", "worst_u95_mm": 1.0}]}, "commission.history[0]"),
    ({"steps": {"T000": None}}, "commission.steps.T000"),
    ({"steps": {"T000": {"touch_x_belt_mm": 5}}}, "commission.steps.T000")])
def test_the_page_refuses_malformed_notes_of_its_own(small_session, tmp_path, capsys, notes,
                                                     field):
    """The session's ``commission`` block, hand-edited: before, serve started with an
    AttributeError/TypeError traceback, or answered 500 on /api/state (after storing a touch).
    Now exit 2 naming the field."""
    pytest.importorskip("flask")
    doc = json.loads(small_session.read_text())
    doc["commission"] = notes
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    from calib.commission.server import CommissionState
    from calib.errors import InputError
    with pytest.raises(InputError, match=f"field '{re.escape(field)}'"):
        CommissionState(path)
    if notes == "x":
        _refused(["commission", "serve", str(path), "--port", "0"], capsys, "s.json")
