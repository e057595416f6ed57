"""The `needle` CLI: every subcommand has --help; expected errors are one line, non-zero, no traceback."""
import subprocess
import sys

import pytest

from needle.cli import SUBCOMMANDS, main


def test_top_level_help(capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["--help"])
    assert exit_info.value.code == 0
    out = capsys.readouterr().out
    for name in SUBCOMMANDS:
        assert name in out


@pytest.mark.parametrize("name", sorted(SUBCOMMANDS))
def test_each_subcommand_has_help(name, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main([name, "--help"])
    assert exit_info.value.code == 0
    assert "usage: needle" in capsys.readouterr().out


def test_expected_error_is_one_line_without_traceback(tmp_path):
    occupied = tmp_path / "occupied"
    occupied.mkdir()
    (occupied / "keep.txt").write_text("earlier results")
    proc = subprocess.run([sys.executable, "-m", "needle.cli", "synth", "--preset", "quick", "--out", str(occupied)],
                          capture_output=True, text=True)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1
    assert (occupied / "keep.txt").read_text() == "earlier results"
