"""Build a C source to a shared library once per machine, cached (numpy and the standard
library only: the runtime imports this on the line).

Used by :mod:`calib.model` (casadi-generated residuals) and :mod:`runtime.native` (the belt
tracker's kernel). The library is cached under ``$SORTCAL_CACHE`` (default
``~/.cache/sortcal``) by a hash of the source and the compiler flags, so gcc runs once per
machine (≈ 0.2 s); the file is written under a temporary name and renamed, so two processes
building at once never load a half-written library. ``SORTCAL_NO_JIT`` (any non-empty value)
turns compiled code off everywhere: callers fall back to their pure-Python/numpy path.
"""
from __future__ import annotations

import hashlib
import logging
import os
import shutil
import subprocess

log = logging.getLogger(__name__)

CFLAGS = ("-O2", "-fPIC", "-shared", "-ffp-contract=off")   # no -ffast-math, no fused
# multiply-adds (the default on ARM): results must equal numpy's bit for bit
BUILD_TIMEOUT_S = 120                  # casadi's generated residuals take gcc ≈ 0.2–5 s
COMPILER_OUTPUT_CHARS = 500            # the end of gcc's message kept in the log
_reported: set[str] = set()            # names whose fallback was already logged (once each)


def cache_dir() -> str:
    return os.environ.get("SORTCAL_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "sortcal")


def jit_disabled() -> bool:
    return bool(os.environ.get("SORTCAL_NO_JIT")) or shutil.which("gcc") is None


def _fall_back(name: str, reason: str, level: int = logging.WARNING) -> None:
    """Log once per library name why compiled code is not used (the caller falls back)."""
    if name not in _reported:
        _reported.add(name)
        log.log(level, "compiled %s not available, using the slower fallback: %s", name, reason)


def build_shared(source: str, name: str) -> str | None:
    """Path of the shared library built from C ``source`` (text), or None when compiled code is
    off (``SORTCAL_NO_JIT``), gcc is missing or the build fails (the caller falls back; the
    reason is logged once per ``name``)."""
    if os.environ.get("SORTCAL_NO_JIT"):
        _fall_back(name, "SORTCAL_NO_JIT is set", logging.INFO)
        return None
    if shutil.which("gcc") is None:
        _fall_back(name, "no gcc on PATH")
        return None
    digest = hashlib.sha256((" ".join(CFLAGS) + "\n" + source).encode()).hexdigest()[:16]
    lib = os.path.join(cache_dir(), f"{name}-{digest}.so")
    if os.path.exists(lib):
        return lib
    try:
        os.makedirs(cache_dir(), exist_ok=True)
        src = lib[:-3] + f".{os.getpid()}.c"
        part = lib + f".{os.getpid()}.tmp"
        with open(src, "w") as fh:
            fh.write(source)
        subprocess.run(["gcc", *CFLAGS, src, "-o", part, "-lm"], check=True,
                       capture_output=True, timeout=BUILD_TIMEOUT_S)
        os.replace(part, lib)
        os.remove(src)
        return lib
    except subprocess.CalledProcessError as exc:   # a broken toolchain must not stop the work
        message = (exc.stderr or b"").decode(errors="replace").strip()[-COMPILER_OUTPUT_CHARS:]
        _fall_back(name, f"gcc exited with status {exc.returncode}: {message}")
    except subprocess.TimeoutExpired:
        _fall_back(name, f"gcc took longer than {BUILD_TIMEOUT_S} s")
    except OSError as exc:
        _fall_back(name, f"cannot build under {cache_dir()}: {exc}")
    return None


def load_built(source_path: str, name: str, wrap):
    """``wrap(path)`` of the library built from the C file ``source_path`` (:func:`build_shared`
    under ``name``), or None when compiled code is unavailable (logged once there) or the file
    cannot be read or the library loaded (``wrap`` raising OSError): the caller falls back."""
    try:
        with open(source_path) as fh:
            lib = build_shared(fh.read(), name)
        return None if lib is None else wrap(lib)
    except OSError:
        return None
