import contextlib
import io
import json
import os
from dataclasses import dataclass
from pathlib import Path

import pytest

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """A test PKI for the OPC UA transport: the controller's pair and trust list, the sorter's
    and the page's client pairs, and a stranger the controller does not trust."""
    pytest.importorskip("asyncua")
    from runtime.link.certs import make_test_pki
    d = tmp_path_factory.mktemp("pki")
    make_test_pki(str(d))
    return str(d)


@pytest.fixture(scope="session")
def real_chessboard_views():
    """OpenCV's 13 left and 13 right chessboard photos (tests/data/chessboard, two cameras of one
    stereo rig) detected once per session (3.5 s of CPU a side): ``{"left": Views, "right":
    Views}``, views named by file name. Tests must not change them."""
    from pathlib import Path

    import cv2

    from perception.boards import Board
    from perception.intrinsics import detect_views
    data, board = Path(__file__).parent / "data" / "chessboard", Board("chessboard", (10, 7), 25.0)
    return {side: detect_views(board, [(p.name, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
                                       for p in sorted(data.glob(f"{side}[0-9]*.jpg"))])
            for side in ("left", "right")}


@dataclass(frozen=True)
class CommandRun:
    """One run of a ``sortcal`` command: its exit code, what it printed and the file it wrote
    (read it afresh in each test: it is shared)."""
    code: int
    out: str
    path: Path

    def camera(self) -> dict | None:
        return json.loads(self.path.read_text())["camera"] if self.path.exists() else None


@pytest.fixture(scope="session")
def real_charuco_default(tmp_path_factory) -> CommandRun:
    """`sortcal intrinsics` with its defaults on the four real ChArUco photos, run once for the
    several files that check what it writes (≈ 4 s a run)."""
    from calib.cli import main as sortcal_main
    from tests.helpers import CHARUCO_ARGS, REAL_CHARUCO
    path = tmp_path_factory.mktemp("real_charuco_default") / "camera.json"
    printed = io.StringIO()
    with contextlib.redirect_stdout(printed):
        code = sortcal_main(["intrinsics", *map(str, sorted(REAL_CHARUCO.glob("img_*.jpg"))),
                             *CHARUCO_ARGS, "-o", str(path)])
    return CommandRun(code, printed.getvalue(), path)
