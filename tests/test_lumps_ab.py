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
