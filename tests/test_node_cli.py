"""Bad flags of the node commands: one line on stderr, exit status 2, no traceback."""

import pytest
from remmerg.node import merge_service_process, robot


@pytest.mark.parametrize("argv", [
    ["--threshold", "2"],
    ["--hset", "0"],
    ["--t-max", "-1"],
    ["--duration", "-1"],
    ["--listen", "bogus"],
])
def test_merger_refuses_bad_flags_in_one_line(argv, capsys, tmp_path):
    assert merge_service_process.main([*argv, "--state", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("remmerg merger: error:")
    assert "Traceback" not in err[0]


@pytest.mark.parametrize("argv", [
    ["--spread", "-1"],
    ["--world", "generated:x"],
    ["--speed", "-1"],
    ["--rate", "0"],
    ["--duration", "nan"],
])
def test_robot_refuses_bad_flags_in_one_line(argv, capsys):
    assert robot.main(["--source", "sim", *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("remmerg robot: error:")
