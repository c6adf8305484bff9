"""A demanding new user, round 6: what the command line did with other programs' files, wrong
option combinations and interruptions, each checked to fail on the code before its fix."""
import os
import subprocess
import sys

import pytest



def _sortcal(args, cwd, timeout=240, env=None):
    return subprocess.run([sys.executable, "-m", "calib.cli", *args], cwd=cwd, text=True,
                          capture_output=True, timeout=timeout,
                          env={**os.environ, "OPENBLAS_NUM_THREADS": "1", **(env or {})})


def test_study_crb_shows_progress_not_dask_logs(tmp_path):
    """Before: ~30 'sortcal: INFO:' lines of dask.distributed (scheduler, nannies, workers
    registered and closed) on stderr, and the scheduler's HTTP server on the fixed port 8787."""
    r = _sortcal(["study", "crb", "-o", "crb.json", "--draws", "2", "--workers", "1",
                  "--no-progress"], tmp_path)
    assert r.returncode == 0, r.stderr
    assert "INFO" not in r.stderr and "8787" not in r.stderr, r.stderr
    assert (tmp_path / "crb.json").exists()


def test_ctrl_c_is_exit_130_without_a_traceback(tmp_path):
    """Before: Ctrl-C printed Python's KeyboardInterrupt traceback (every command)."""
    import signal
    import time
    p = subprocess.Popen([sys.executable, "-m", "calib.cli", "simulate-stream", "-o", "d",
                          "--lumps", "100000"], cwd=tmp_path,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    time.sleep(2.0)
    p.send_signal(signal.SIGINT)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130 and "interrupted" in err, err     # 14 s of work, stopped at 2 s
    assert "Traceback" not in err, err
    assert not (tmp_path / "d").exists() and not list(tmp_path.iterdir())   # no half-built DIR


def test_ctrl_c_during_mcmc_waits_for_the_chunk():
    """Before: raised inside the log-probability, emcee printed its own traceback and every
    walker's parameters (stdout) before `uncertainty` ended."""
    import signal

    from calib.uncertainty.mcmc import _interrupt_between_chunks
    with pytest.raises(KeyboardInterrupt):
        with _interrupt_between_chunks():
            os.kill(os.getpid(), signal.SIGINT)      # not raised here, inside emcee's call
            inside = True
    assert inside and signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_study_workers_ignore_ctrl_c():
    """Before: Ctrl-C reached the dask worker processes too, each printing a traceback."""
    import signal

    from studies.montecarlo.runner import _workers_ignore_ctrl_c
    with _workers_ignore_ctrl_c():
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler
