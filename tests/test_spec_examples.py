"""The worked examples of docs/spec.md hold for the code (the document and the code agree)."""
from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from kinematics.belt import encoder_delta
from kinematics.delta import DeltaGeometry

SPEC = (Path(__file__).resolve().parent.parent / "docs" / "spec.md").read_text(encoding="utf-8")


def _section(n: int) -> str:
    start = SPEC.index(f"## §{n} ")
    end = SPEC.find("<!-- §", start)
    return SPEC[start:end]


def _number(text: str) -> int:
    """'4 294 967 293 (2^32 − 3)' → 4294967293; '−2^31 (…)' → −2147483648; '+8 (…)' → 8."""
    text = text.split("(")[0].strip().replace("−", "-").replace(" ", "")
    sign = -1 if text.startswith("-") else 1
    text = text.lstrip("+-")
    value = 2 ** int(text[2:]) if text.startswith("2^") else int(text)
    return sign * value


def _delta_examples():
    rows = re.findall(r"^\| ([^|]+) \| ([^|]+) \| ([^|]+) \|$", _section(1), flags=re.M)
    out = []
    for e2, e1, d in rows:
        if e2.strip().startswith("E"):
            continue                               # the header row
        bits, signed = (16, True) if "16-bit signed" in e2 else (32, False)
        out.append((_number(e2), _number(e1), _number(d), bits, signed))
    return out


def test_spec_has_the_examples():
    assert len(_delta_examples()) == 5


@pytest.mark.parametrize("e2, e1, delta, bits, signed", _delta_examples())
def test_encoder_difference_examples(e2, e1, delta, bits, signed):
    assert encoder_delta(e2, e1, bits, signed) == delta


def test_delta_reference_numbers():
    rows = re.findall(r"^\| (-?[−\d., ]+) \| ([−\d., ]+) \|$", _section(2), flags=re.M)
    assert len(rows) == 3
    robot = DeltaGeometry.nominal()
    for joints, tcp in rows:
        q = np.array([float(v.replace("−", "-")) for v in joints.split(",")])
        p = np.array([float(v.replace("−", "-")) for v in tcp.split(",")])
        assert robot.fk(q) == pytest.approx(p, abs=6e-5)   # printed to 4 decimals
        assert robot.ik(p) == pytest.approx(q, abs=1e-3)   # p is rounded to 1e-4 mm
