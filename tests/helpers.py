"""Shared builders for tests: a tiny valid session to break in one place at a time, rendered
board views and the real ChArUco photos' command line (built once, handed out as copies)."""
import copy
import functools
from pathlib import Path

from studies.cell import make_cell

REAL_CHARUCO = Path(__file__).parent / "data" / "charuco"
CHARUCO_ARGS = ["--board", "charuco", "--squares", "5", "7", "--square-mm", "40",
                "--marker-mm", "20", "--dictionary", "DICT_6X6_250"]


@functools.lru_cache(maxsize=None)
def _cell(seed=0, sighting="pixel", n_targets=10, n_touches=22, n_validation=40):
    return make_cell(seed=seed, sighting=sighting, n_targets=n_targets, n_touches=n_touches,
                     n_validation=n_validation)


def small_cell(**kw):
    return _cell(**kw)


def session_doc(**kw) -> dict:
    """A fresh deep copy of a small simulated session (safe to mutate)."""
    return copy.deepcopy(_cell(**kw).session)


@functools.lru_cache(maxsize=None)
def _rendered(kind, lens, n_views, seed, corner_views):
    from studies.bench.intrinsics import BOARDS, MILD, STRONG, synthetic_views
    images = []
    views, errors = synthetic_views(BOARDS[kind], {"mild": MILD, "strong": STRONG}[lens],
                                    n_views=n_views, seed=seed, images=images,
                                    corner_views=corner_views)
    return views, errors, images


def rendered_views(kind, lens="mild", *, n_views, seed, corner_views=0):
    """:func:`studies.bench.intrinsics.synthetic_views` of ``BOARDS[kind]`` through the MILD or
    STRONG lens: (views, per-view detection errors, rendered images), a fresh deep copy of one
    rendering per argument set (rendering and detecting 13 views takes ≈ 10 s)."""
    return copy.deepcopy(_rendered(kind, lens, n_views, seed, corner_views))


@functools.lru_cache(maxsize=None)
def _calibrated(kind, lens, n_views, seed, corner_views, candidates):
    from perception.intrinsics import calibrate_views
    views = copy.deepcopy(_rendered(kind, lens, n_views, seed, corner_views)[0])
    return calibrate_views(views, candidates=candidates)


def rendered_calibration(kind, lens="mild", *, n_views, seed, corner_views=0, candidates):
    """``calibrate_views`` of :func:`rendered_views` (a fresh deep copy of one fit)."""
    return copy.deepcopy(_calibrated(kind, lens, n_views, seed, corner_views, tuple(candidates)))


def process_cpu_s(pid: int) -> float:
    """CPU seconds (user + system) process ``pid`` has used so far (Linux: /proc/PID/stat)."""
    import os
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def wait_for_cpu(proc, cpu_s: float, timeout_s: float = 120.0) -> None:
    """Wait until the child ``proc`` (a Popen) has used ``cpu_s`` of CPU: a point in its work
    that does not move with the machine's load (at load 20, 2 s of wall time can still be
    its imports). AssertionError if it ended first or the time ran out."""
    import time
    t_end = time.monotonic() + timeout_s
    while process_cpu_s(proc.pid) < cpu_s:
        assert proc.poll() is None, "the process ended before it had used the CPU waited for"
        assert time.monotonic() < t_end, f"the process used < {cpu_s} s of CPU in {timeout_s} s"
        time.sleep(0.02)


def refused(capsys, argv, field):
    """``sortcal argv`` run in this process: exit 2 naming ``field``, no traceback; its
    stderr."""
    from calib.cli import main
    status = main(argv)
    err = capsys.readouterr().err
    assert status == 2, err
    assert f"field '{field}'" in err, err
    assert "Traceback" not in err
    return err
