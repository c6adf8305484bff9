"""calib.native: a C build that cannot be done falls back, and says why once."""
from __future__ import annotations

import logging
import shutil

import pytest

from calib import native


@pytest.fixture
def fresh(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "_reported", set())
    monkeypatch.setenv("SORTCAL_CACHE", str(tmp_path))
    monkeypatch.delenv("SORTCAL_NO_JIT", raising=False)
    return tmp_path


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_failed_build_is_logged_once_with_gccs_reason(fresh, caplog):
    caplog.set_level(logging.INFO, logger="calib.native")
    broken = "int f(void) { return undeclared_name; }\n"
    assert native.build_shared(broken, "broken_kernel") is None
    assert native.build_shared(broken, "broken_kernel") is None
    records = [r for r in caplog.records if r.name == "calib.native"]
    assert len(records) == 1 and records[0].levelno == logging.WARNING
    assert "broken_kernel" in records[0].getMessage()
    assert "gcc exited with status" in records[0].getMessage()
    assert "undeclared_name" in records[0].getMessage()      # the compiler's own words
    assert not list(fresh.glob("broken_kernel-*.so"))


@pytest.mark.skipif(shutil.which("gcc") is None, reason="needs gcc")
def test_good_build_is_cached_and_silent(fresh, caplog):
    caplog.set_level(logging.INFO, logger="calib.native")
    lib = native.build_shared("int f(void) { return 1; }\n", "good_kernel")
    assert lib is not None and lib.startswith(str(fresh))
    assert native.build_shared("int f(void) { return 1; }\n", "good_kernel") == lib
    assert not [r for r in caplog.records if r.name == "calib.native"]


def test_no_jit_is_an_informational_fallback(fresh, monkeypatch, caplog):
    caplog.set_level(logging.INFO, logger="calib.native")
    monkeypatch.setenv("SORTCAL_NO_JIT", "1")
    assert native.build_shared("int f(void) { return 1; }\n", "any_kernel") is None
    (record,) = [r for r in caplog.records if r.name == "calib.native"]
    assert record.levelno == logging.INFO and "SORTCAL_NO_JIT" in record.getMessage()
