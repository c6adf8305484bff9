import os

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
