"""studies.bench.lumps_ab loads another revision's detector from its whole perception package,
for a base with the single perception/lumps.py (bb73199) and one with the package (HEAD)."""
import subprocess
from pathlib import Path

import pytest

from studies.bench.lumps_ab import BASE_PACKAGE, base_detector

ROOT = Path(__file__).resolve().parent.parent


def _has(rev: str) -> bool:
    return subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", f"{rev}^{{commit}}"],
                          capture_output=True).returncode == 0


@pytest.mark.parametrize("rev", ["bb73199", "HEAD"])
def test_the_base_detector_is_the_revisions_own_code(rev):
    if not _has(rev):
        pytest.skip(f"{rev} is not in this clone's history")
    lumps, background = base_detector(rev)
    assert lumps.__name__ == f"{BASE_PACKAGE}.lumps"
    assert background.__name__ == f"{BASE_PACKAGE}.background"
    # every name the detector looks up comes from the base's package, none from this tree's
    detect = lumps.detect_lumps
    assert detect.__module__.startswith(BASE_PACKAGE)
    used = [v for v in detect.__globals__.values() if callable(v) and hasattr(v, "__module__")]
    own = [v.__module__ for v in used if (v.__module__ or "").startswith("perception")]
    assert own == [] and any(v.__module__.startswith(BASE_PACKAGE) for v in used)


def test_paired_ratios_are_per_frame_medians_all_and_slowest():
    from studies.bench.lumps_ab import paired_ratios
    a = [10.0, 20.0, 30.0, 40.0, 50.0]
    b = [11.0, 20.0, 27.0, 36.0, 40.0]          # ratios 1.1, 1.0, 0.9, 0.9, 0.8
    every, slow = paired_ratios(a, b, slowest=2)
    assert every == 0.9
    assert abs(slow - 0.85) < 1e-12              # frames of 50 and 40 ms: 0.8 and 0.9
