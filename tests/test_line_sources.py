"""The video and camera sources of ``sortcal run`` (OpenCV VideoCapture + ``--encoder-csv``)."""
import subprocess
import sys

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

N_FRAMES = 3
CODEC_TOLERANCE_PX = 1.5       # MJPG is lossy: centres move by a fraction of a pixel


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    """Three rendered belt frames as an MJPG .avi, their encoder CSV and the lumps' truth."""
    from perception.render import render_belt_frame
    d = tmp_path_factory.mktemp("video")
    frames = [render_belt_frame(seed=200 + k, n_lumps=5) for k in range(N_FRAMES)]
    h, w = frames[0].image.shape
    path = str(d / "belt.avi")
    writer = cv2.VideoWriter(path, cv2.VideoWriter_fourcc(*"MJPG"), 7.0, (w, h), isColor=False)
    assert writer.isOpened()
    for fr in frames:
        writer.write(fr.image)
    writer.release()
    rows = ["frame,encoder,t_s"] + [f"{k},{5000 + 1400 * k},{0.5 + k / 7:.4f}" for k in range(N_FRAMES)]
    (d / "encoder.csv").write_text("\n".join(rows) + "\n")
    return path, str(d / "encoder.csv"), frames


def test_video_source_yields_encoder_time_and_lumps_per_frame(video):
    from runtime.sources import VideoSource, open_source
    path, enc_csv, truth = video
    src = open_source(path, cal=None, encoder_csv=enc_csv)
    assert isinstance(src, VideoSource)
    got = list(src)
    assert len(got) == N_FRAMES
    for k, (frame, fr) in enumerate(zip(got, truth, strict=True)):
        t_s, enc, u, v, radius, height, cls, index = frame
        assert (enc, index) == (5000 + 1400 * k, k)
        assert t_s == pytest.approx(0.5 + k / 7, abs=1e-4)
        complete = fr.complete_lumps
        assert len(complete) >= 2
        centres = np.column_stack([u, v])
        for lump in complete:                   # every complete lump found near its true centre
            dist = np.hypot(*(centres - np.asarray(lump.centroid_px)).T)
            assert dist.min() <= CODEC_TOLERANCE_PX, (k, lump.index, dist.min())
        assert (radius > 0).all() and (height == 50.0).all()
        assert set(cls.tolist()) <= {-1, 0, 1}


def test_video_stops_at_the_shorter_of_video_and_encoder_csv(video, tmp_path):
    from runtime.sources import open_source
    path, _, _ = video
    long_csv = tmp_path / "enc.csv"
    long_csv.write_text("frame,encoder\n" + "".join(f"{k},{100 * k}\n" for k in range(10)))
    got = list(open_source(path, cal=None, fps=10.0, encoder_csv=str(long_csv)))
    assert [f[1] for f in got] == [0, 100, 200]
    assert [f[0] for f in got] == pytest.approx([0.0, 0.1, 0.2])     # no t_s: k / fps


@pytest.mark.parametrize("spec, words", [("camera:7", "no camera"), ("camera:x", "must be a number")])
def test_a_missing_camera_is_an_input_error(tmp_path, spec, words):
    from calib.errors import InputError
    from runtime.sources import open_source
    enc = tmp_path / "enc.csv"
    enc.write_text("frame,encoder\n0,0\n")
    with pytest.raises(InputError, match=words):
        open_source(spec, cal=None, encoder_csv=str(enc))


def test_an_unreadable_video_is_an_input_error(tmp_path):
    from calib.errors import InputError
    from runtime.sources import open_source
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video at all" * 10)
    enc = tmp_path / "enc.csv"
    enc.write_text("frame,encoder\n0,0\n")
    with pytest.raises(InputError, match="cannot open it as a video"):
        open_source(str(bad), cal=None, encoder_csv=str(enc))


@pytest.fixture(scope="module")
def calibration(tmp_path_factory):
    from studies.stream import StreamConfig, simulate_stream, write_stream
    d = tmp_path_factory.mktemp("cal")
    return write_stream(simulate_stream(StreamConfig(lumps=20, seed=3)), d)["calibration"]


def test_sortcal_run_without_a_camera_exits_2_quickly(calibration, tmp_path):
    """No camera on this machine: exit 2 naming the source, no traceback, no wait for the
    controller (nothing listens on the URL)."""
    enc = tmp_path / "enc.csv"
    enc.write_text("frame,encoder\n0,0\n")
    run = subprocess.run([sys.executable, "-m", "calib.cli", "run", "--calibration", calibration,
                          "--source", "camera:7", "--encoder-csv", str(enc),
                          "--controller", "tcp://127.0.0.1:9"],
                         capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert run.returncode == 2, run.stderr
    assert "camera:7" in run.stderr and "no camera" in run.stderr
    assert "Traceback" not in run.stderr


STEP_MM = 60.0                  # belt travel between frames


@pytest.fixture(scope="module")
def moving_belt(tmp_path_factory, calibration):
    """Ten frames of one belt scene moving STEP_MM per frame (the camera carried back along the
    belt, same lumps), as PNGs + frames.csv and as an MJPG video + encoder CSV."""
    import json

    from perception.render import looking_down, render_belt_frame
    d = tmp_path_factory.mktemp("belt")
    scale = json.loads(open(calibration).read())["encoder_scale_mm_per_count"]
    counts = round(STEP_MM / scale)
    (d / "images").mkdir()
    rows, lumps, writer = ["image,encoder,t_s"], set(), None
    for k in range(10):
        H = looking_down()
        H[0, 3] = -STEP_MM * k
        fr = render_belt_frame(seed=7, n_lumps=8, camera_to_belt=H)
        lumps |= {t.index for t in fr.lumps if t.visible}
        cv2.imwrite(str(d / "images" / f"f{k}.png"), fr.image)
        rows.append(f"f{k}.png,{10000 + counts * k},{k / 7:.4f}")
        if writer is None:
            h, w = fr.image.shape
            writer = cv2.VideoWriter(str(d / "belt.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 7.0, (w, h),
                                     isColor=False)
        writer.write(fr.image)
    writer.release()
    (d / "images" / "frames.csv").write_text("\n".join(rows) + "\n")
    (d / "encoder.csv").write_text("\n".join(rows).replace("image,", "frame,") + "\n")
    return {"images": str(d / "images"), "video": str(d / "belt.avi"), "encoder": str(d / "encoder.csv"),
            "lumps": len(lumps)}


@pytest.mark.parametrize("kind", ["images", "video"])
def test_sortcal_run_from_images_or_video_to_the_controller(moving_belt, calibration, tmp_path, kind):
    """``sortcal run --source IMAGE_DIR | VIDEO`` → controller-sim over TCP: the gangue lumps
    found in the frames become targets, each picked once. (The classifier's texture features
    see the MJPG blocks: fewer lumps are called gangue in the video than in the PNGs.)"""
    import json

    from tests.test_line_run import _start_controller_cli
    ctl, url = _start_controller_cli(["--listen", "tcp://127.0.0.1:0", "--cell", calibration], tmp_path)
    source = ["--source", moving_belt[kind]]
    if kind == "video":
        source += ["--encoder-csv", moving_belt["encoder"]]
    try:
        run = subprocess.run([sys.executable, "-m", "calib.cli", "run", "--calibration", calibration,
                              *source, "--controller", url], capture_output=True, text=True, timeout=60,
                             cwd=tmp_path)
    finally:
        ctl.send_signal(2)
        out, err = ctl.communicate(timeout=30)
    assert run.returncode == 0, run.stderr
    summary = json.loads(run.stdout.strip().splitlines()[-1])
    assert summary["frames"] == 10
    assert {"images": 4, "video": 2}[kind] <= summary["targets"] <= moving_belt["lumps"]
    assert summary["success"] == summary["targets"]
    csum = json.loads(out.strip().splitlines()[-1])
    assert csum["picked"] == summary["targets"] and csum["duplicate_picks"] == 0


def _run_source(calibration, tmp_path, *source):
    """``sortcal run`` on a source with a controller URL nothing listens on: input errors must
    come first, before any connection."""
    return subprocess.run([sys.executable, "-m", "calib.cli", "run", "--calibration", calibration,
                           *source, "--controller", "tcp://127.0.0.1:9"], capture_output=True,
                          text=True, timeout=60, cwd=tmp_path)


def test_images_of_another_size_than_the_camera_are_refused(calibration, tmp_path):
    """Pixels of an image of another size than the calibrated camera's would land at wrong belt
    positions without a word: refused before the line starts, naming the image."""
    d = tmp_path / "small"
    d.mkdir()
    cv2.imwrite(str(d / "a.png"), np.full((480, 640), 90, np.uint8))
    (d / "frames.csv").write_text("image,encoder,t_s\na.png,1000,0.0\n")
    run = _run_source(calibration, tmp_path, "--source", str(d))
    assert run.returncode == 2, run.stderr
    assert "a.png" in run.stderr and "640×480" in run.stderr and "Traceback" not in run.stderr


@pytest.mark.parametrize("row, field", [("a.png,1000,nan", "t_s"), ("a.png,-5,0.0", "encoder"),
                                        ("a.png,99999999999999,0.0", "encoder")])
def test_bad_frames_csv_rows_are_named(calibration, tmp_path, row, field):
    d = tmp_path / "bad"
    d.mkdir()
    (d / "frames.csv").write_text(f"image,encoder,t_s\n{row}\n")
    run = _run_source(calibration, tmp_path, "--source", str(d))
    assert run.returncode == 2, run.stderr
    assert "frames.csv" in run.stderr and "row 1" in run.stderr and field in run.stderr
    assert "Traceback" not in run.stderr
