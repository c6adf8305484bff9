"""The faults the input scan found (``python -m studies.bench.input_scan``: text options holding
numbers, contradicting options, files of the wrong kind; figures in docs/benchmarks.md). Each
case fails on the code before the scan: the command ran (exit 0), tracebacked or named the
wrong thing. The commands are run in this process and stop before any work, so each is fast."""
import pytest

from calib.cli import main
from tests.helpers import refused


_refused = refused


@pytest.mark.parametrize("argv, field", [
    (["run", "--calibration", "c.json", "--source", "s.csv", "--controller",
      "tcp://127.0.0.1:1", "--status-http", ""], "--status-http"),       # ran, no endpoint
    (["run", "--calibration", "c.json", "--source", "s.csv", "--controller",
      "tcp://127.0.0.1:1", "--status-http", "127.0.0.1:0", "--status-token", " "],
     "--status-token"),                                                  # an open endpoint
    (["commission", "serve", "s.json", "--port", "0", "--controller", ""], "--controller"),
    (["detect", "f.png", "--classifier", ""], "--classifier"),           # the built-in model
])
def test_a_blank_text_option_is_refused_not_taken_as_left_out(capsys, tmp_path, argv, field):
    _refused(capsys, [a.replace("{tmp}", str(tmp_path)) for a in argv], field)


@pytest.mark.parametrize("text", ["", ",", "default,,yaw3", " , "])
def test_a_list_of_names_with_an_empty_name_is_refused(text):
    """``--conditions ,`` ran no cell, then read a results file never written (traceback);
    ``--conditions ''`` ran every condition."""
    from calib.errors import InputError
    from studies.montecarlo.conditions import parse_conditions, parse_methods
    with pytest.raises(InputError, match="empty condition") as exc:
        parse_conditions(text)
    assert exc.value.field == "--conditions"
    with pytest.raises(InputError) as exc:
        parse_methods(text)
    assert exc.value.field == "--methods"
    assert parse_conditions("default,default") == ["default"]
    with pytest.raises(InputError) as exc:
        parse_conditions("nosuch", "--condition")          # study crb's option is singular
    assert exc.value.field == "--condition"


@pytest.mark.parametrize("url", ["tcp:// 127.0.0.1:7700", "tcp://256.1.1.1:7700",
                                 "tcp://x..y:7700", "opc.tcp://ctrl 1:4840"])
def test_a_controller_url_with_a_host_no_one_can_reach_is_refused(url):
    """' 127.0.0.1' and 256.1.1.1 were taken: the link retried them, 'never reached', exit 3."""
    from runtime.link import parse_url
    with pytest.raises(ValueError, match="host|IP address"):
        parse_url(url)
    for good in ("tcp://127.0.0.1:7700", "tcp://[::1]:7700", "opc.tcp://ctrl-1.local:4840",
                 "tcp://10.0.0.5:0"):
        parse_url(good)


@pytest.mark.parametrize("host", [" 127.0.0.1", "256.1.1.1", "127.0.0.1:80", "a b"])
def test_commission_serve_refuses_a_host_that_is_no_address(capsys, host):
    """With a token (without one, any host but loopback is refused for that)."""
    _refused(capsys, ["commission", "serve", "s.json", "--port", "0", "--host", host, "--token",
                      "t"], "--host")


def test_status_http_refuses_a_host_that_is_no_address():
    from runtime.hostport import split_hostport
    for text in (" 127.0.0.1:0", "256.1.1.1:0"):
        with pytest.raises(ValueError):
            split_hostport(text)
    assert split_hostport("localhost:0") == ("localhost", 0)


@pytest.mark.parametrize("figure", [
    "misplace_mm=NaN",                                  # NaN: a traceback writing the truth
    "pixel_um=0",                                       # ZeroDivisionError
    "belt_yaw_deg=1e300", "camera_height_mm=-900", "touch_heights_mm=[-50]",
    "image_size=[1e9,1e9]", "belt_width_mm=0", "sightings_per_target=0",
    "joint_resolution_deg=-1",
    "seed=-1"])                                         # named '--seed', not the --set given
def test_simulate_set_refuses_a_figure_outside_its_range(capsys, tmp_path, figure):
    _refused(capsys, ["simulate", "-o", str(tmp_path / "sim"), "--targets", "6", "--touches",
                      "14", "--set", figure], "--set")
    assert not (tmp_path / "sim").exists()


@pytest.mark.parametrize("sets", [["--targets", "6", "--set", "n_targets=10"],
                                  ["--set", "belt_yaw_deg=1", "--set", "belt_yaw_deg=2"]])
def test_simulate_set_refuses_a_figure_given_twice(capsys, tmp_path, sets):
    """The last one was taken silently."""
    err = _refused(capsys, ["simulate", "-o", str(tmp_path / "sim"), *sets], "--set")
    assert "given twice" in err


@pytest.mark.parametrize("extra, field", [
    (["--dedup", "paper", "--min-hits", "3"], "--min-hits"),
    (["--dedup", "paper", "--gate-mm", "5"], "--gate-mm"),
    (["--delta-mm", "5"], "--delta-mm"),                    # Eq. 18's tolerance, track dedup
    (["--r-max-mm", "50"], "--r-max-mm"),                   # the paper sieve's, bbox sieve
    (["--picks", "{tmp}/p.csv", "--dedup", "paper"], "--dedup"),   # the line ignores both
    (["--picks", "{tmp}/p.csv", "--min-hits", "4"], "--min-hits"),
])
def test_replay_refuses_a_setting_that_has_no_effect(capsys, tmp_path, extra, field):
    argv = ["replay", "cal.json", "stream.csv", "-o", str(tmp_path / "t.csv"), *extra]
    _refused(capsys, [a.replace("{tmp}", str(tmp_path)) for a in argv], field)


@pytest.mark.parametrize("extra, field", [(["--drop-for", "5"], "--drop-for"),
                                          (["--pki", "."], "--pki")])
def test_controller_sim_refuses_an_option_without_effect(capsys, extra, field):
    _refused(capsys, ["controller-sim", "--listen", "tcp://127.0.0.1:0", "--cell", "c.json",
                      *extra], field)


def test_a_classifier_factory_that_fails_is_refused_naming_the_option(capsys):
    """``--classifier json:loads`` called loads() with no argument: a TypeError traceback."""
    from perception.classify import load_classifier
    with pytest.raises(ValueError, match="calling it gave TypeError"):
        load_classifier("json:loads")


@pytest.fixture(scope="module")
def stream_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("stream") / "s"
    assert main(["simulate-stream", "-o", str(d), "--lumps", "20"]) == 0
    return d


@pytest.mark.parametrize("name", ["nosuch", "GANGUE"])
def test_run_refuses_a_pick_class_the_source_does_not_have(capsys, stream_dir, name):
    """A warning, then a run that picked nothing, exit 0; refused before connecting."""
    _refused(capsys, ["run", "--calibration", str(stream_dir / "calibration.json"), "--source",
                      str(stream_dir / "stream.csv"), "--controller", "tcp://127.0.0.1:1",
                      "--pick-class", name], "--pick-class")


@pytest.mark.parametrize("name", ["CharucoBoard", "__doc__", "getPredefinedDictionary"])
def test_intrinsics_refuses_an_aruco_attribute_that_is_no_dictionary(capsys, tmp_path, name):
    """Any attribute of cv2.aruco passed as a dictionary name: a TypeError traceback."""
    from pathlib import Path
    image = sorted((Path(__file__).parent / "data" / "charuco").glob("img_0*.jpg"))[0]
    _refused(capsys, ["intrinsics", str(image), "--board", "charuco", "--squares", "5", "7",
                      "--square-mm", "40", "--marker-mm", "20", "--dictionary", name, "-o",
                      str(tmp_path / "cam.json")], "--dictionary")


def test_simulate_refuses_more_misplaced_touches_than_touches(capsys, tmp_path):
    _refused(capsys, ["simulate", "-o", str(tmp_path / "sim"), "--targets", "6", "--touches",
                      "14", "--set", "misplaced_touches=100"], "--set")


@pytest.fixture(scope="module")
def cell_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("cell") / "c"
    assert main(["simulate", "-o", str(d), "--targets", "6", "--touches", "14",
                 "--validation", "5"]) == 0
    return d


def test_calibrate_refuses_a_belt_y_range_with_no_workspace(capsys, cell_dir, tmp_path):
    """--belt-y 5000 6000: the workspace check judged no point at all and passed, exit 0."""
    out = tmp_path / "cal.json"
    _refused(capsys, ["calibrate", str(cell_dir / "session.json"), "-o", str(out), "--quiet",
                      "--belt-y", "5000", "6000"], "--belt-y")
    assert not out.exists()


def test_uncertainty_of_a_calibration_that_is_no_fit_names_its_file(capsys, cell_dir,
                                                                      stream_dir, tmp_path):
    cal = str(stream_dir / "calibration.json")                # method 'truth'
    err = _refused(capsys, ["uncertainty", str(cell_dir / "session.json"), cal, "--report",
                            str(tmp_path / "rep"), "--no-mcmc", "--quiet"], "method")
    assert cal in err


def test_uncertainty_refuses_an_mcmc_time_limit_without_mcmc(capsys, tmp_path):
    _refused(capsys, ["uncertainty", "s.json", "c.json", "--report", str(tmp_path / "r"),
                      "--no-mcmc", "--max-mcmc-seconds", "10"], "--max-mcmc-seconds")
