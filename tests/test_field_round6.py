"""A demanding new user, round 6: what the command line did with other programs' files, wrong
option combinations and interruptions, each checked to fail on the code before its fix."""
import os
import subprocess
import sys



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
