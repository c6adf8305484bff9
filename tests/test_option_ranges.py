"""Every numeric option of every subcommand has a declared range (calib.option_range), and the
hostile values of the range scan (studies/bench/option_scan.py) meet it at the parser: no option
takes 1e300 or 2**63, none takes 1e-300 while refusing 0, no integer option takes 0.5. The
commands themselves run in the slow scan (last test); figures in docs/benchmarks.md."""
import pytest

from calib.cli import build_parser, main
from calib.option_range import bounds_of
from studies.bench import option_scan


def _leaves():
    return dict(option_scan.walk(build_parser()))


def test_every_numeric_option_declares_a_range_holding_its_default():
    options = option_scan.numeric_options(build_parser())
    assert len(options) > 80
    for words, action, _ in options:
        where = f"{' '.join(words)} {action.option_strings[-1]}"
        bounds = bounds_of(action)
        assert bounds is not None, f"{where}: no declared range (calib.option_range.ranged)"
        default = action.default
        for v in default if isinstance(default, (list, tuple)) else [default]:
            assert v is None or bounds[0] <= v <= bounds[1], where


def test_the_scan_values_meet_every_range_at_the_parser():
    """About 450 (option, value) pairs in well under a second, no command run."""
    leaves = _leaves()
    accepted = set()
    for words, action, kind in option_scan.numeric_options(build_parser()):
        values = option_scan.HOSTILE + (option_scan.HOSTILE_INT_EXTRA if kind == "int" else ())
        for text in values:
            if option_scan.parser_verdict(leaves[words], action, text) == "accepted":
                accepted.add((" ".join(words), action.option_strings[-1], text))
    huge = sorted(a for a in accepted if a[2] in ("1e300", str(2**63), "0.5"))
    assert not huge
    tiny_but_not_zero = sorted(a for a in accepted if a[2] == "1e-300"
                               and (a[0], a[1], "0") not in accepted)
    assert not tiny_but_not_zero
    assert ("run", "--fps", "0") not in accepted and ("run", "--fps", "1e-300") not in accepted


def test_the_spec_lists_every_range_as_the_parser_declares_it():
    from pathlib import Path

    from calib.option_range import range_table
    spec = (Path(__file__).parents[1] / "docs" / "spec.md").read_text()
    block = spec.split("<!-- range-table:")[1].split("<!-- /range-table -->")[0]
    assert block.split("-->", 1)[1].strip() == range_table(build_parser())


def test_every_subcommand_has_a_working_command_in_the_scan():
    assert set(_leaves()) == set(option_scan.BASE)


@pytest.mark.parametrize("argv, option", [
    (["run", "--calibration", "c.json", "--source", "s.csv", "--controller",
      "tcp://127.0.0.1:1", "--fps", "1e-300"], "--fps"),
    (["detect", "x.png", "--contrast", "1e-300"], "--contrast"),
    (["commission", "next", "s.json", "--tolerance", "1e-300"], "--tolerance"),
    (["study", "montecarlo", "-o", "r.csv", "--workers", str(2**63)], "--workers"),
    (["simulate", "-o", "d", "--targets", str(2**63)], "--targets"),
    (["controller-sim", "--listen", "tcp://127.0.0.1:0", "--cell", "c.json", "--seed", "-1"],
     "--seed"),
])
def test_out_of_range_is_exit_2_naming_the_option_before_any_file_is_read(
        tmp_path, capsys, monkeypatch, argv, option):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert f"field '{option}'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_the_range_scan_finds_no_traceback_hang_or_unnamed_refusal(tmp_path):
    """Every subcommand, every numeric option × hostile value, every file argument × hostile
    path, each in a subprocess (about 10 minutes on two cores)."""
    cases = option_scan.scan(jobs=2, fixtures=tmp_path / "fixtures")
    bad = [(c.words, c.what, c.value, c.outcome, c.tail[-200:]) for c in cases
           if c.outcome not in ("refused", "accepted")]
    assert not bad
    leaves = _leaves()
    for c in cases:          # a value a command took is one its declared range takes
        if c.kind == "number" and c.outcome == "accepted":
            action = next(a for a in leaves[c.words]._actions if c.what in a.option_strings)
            assert option_scan.parser_verdict(leaves[c.words], action, c.value) == "accepted", c


def test_detect_with_a_belt_level_that_takes_the_belt_for_material_is_exit_3(tmp_path, capsys):
    """`detect --belt-level 0` (or 20, 250: any level far from the belt's) found one "lump" of
    the whole 2592×2048 frame, exit 0; the range cannot say which level is wrong for an image,
    so such a result is flagged: written, exit 3."""
    import cv2

    from perception.render import conditions, render_belt_frame
    image = tmp_path / "f.png"
    cv2.imwrite(str(image), render_belt_frame(400, 6, appearance=conditions("dark")).image)
    assert main(["detect", str(image), "--json", "--belt-level", "0"]) == 3
    assert "one region covers more than 50% of the frame" in capsys.readouterr().err
    assert main(["detect", str(image), "--json"]) == 0
