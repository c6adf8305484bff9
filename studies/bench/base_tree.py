"""Another revision's packages imported next to this tree's, for A/B benchmarks in one process.

``git archive REV PACKAGES`` into a temporary folder (removed when the process ends), each
package renamed ``_base_<name>`` and the packages' imports of one another rewritten to those
names, so that the base's code never runs this tree's modules of the same packages (packages
not listed are shared: the base imports this tree's).
"""
from __future__ import annotations

import atexit
import importlib
import io
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

PREFIX = "_base_"
ROOT = Path(__file__).resolve().parents[2]


def import_base(rev: str, packages, modules=()) -> list:
    """The modules ``modules`` (dotted names inside ``packages``, e.g. ``"runtime.pipeline"``)
    of revision ``rev``, its ``packages`` imported as ``_base_<name>``."""
    packages = list(packages)
    folder = Path(tempfile.mkdtemp(prefix="base_tree_"))
    atexit.register(shutil.rmtree, folder, ignore_errors=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", rev, *packages],
                             check=True, capture_output=True).stdout
    with tarfile.open(fileobj=io.BytesIO(archive)) as tar:
        tar.extractall(folder, filter="data")
    own = re.compile(r"^(\s*(?:from|import)\s+)(%s)\b" % "|".join(map(re.escape, packages)),
                     re.MULTILINE)
    for name in packages:
        package = folder / f"{PREFIX}{name}"
        (folder / name).rename(package)
        for path in package.rglob("*.py"):
            text = path.read_text(encoding="utf-8")
            path.write_text(own.sub(rf"\1{PREFIX}\2", text), encoding="utf-8")
    sys.path.insert(0, str(folder))
    return [importlib.import_module(PREFIX + m) for m in modules]
