"""The light install: a command whose extra is missing names the extra (exit 2)."""
import sys

from calib.cli import EXTRA_OF_MODULE, main


def test_missing_extra_is_named(monkeypatch, capsys, tmp_path):
    img = tmp_path / "a.png"
    img.write_bytes(b"\x89PNG")
    monkeypatch.setitem(sys.modules, "cv2", None)        # import cv2 → ModuleNotFoundError
    for name in [m for m in list(sys.modules) if m.startswith("perception")]:
        monkeypatch.delitem(sys.modules, name)
    assert main(["detect", str(img)]) == 2
    err = capsys.readouterr().err
    assert "'perception' extra" in err and "pip install 'sortcal[perception]'" in err
    assert "Traceback" not in err


def test_every_heavy_module_has_an_extra_in_pyproject():
    import pathlib
    import tomllib
    doc = tomllib.loads((pathlib.Path(__file__).parents[1] / "pyproject.toml").read_text())
    extras = doc["project"]["optional-dependencies"]
    core = " ".join(doc["project"]["dependencies"])
    assert "casadi" not in core and "opencv" not in core and "asyncua" not in core
    for extra in set(EXTRA_OF_MODULE.values()) - {"core (reinstall sortcal)"}:
        assert extra in extras
    assert set(extras["all"][0].split("[")[1].rstrip("]").split(",")) >= {"calib", "perception", "studies",
                                                                        "link", "web"}
