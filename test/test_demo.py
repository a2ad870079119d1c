"""`marl-ros demo`: runs the three simulators in-process and explains what it shows."""

from __future__ import annotations

import pytest

from marl_ros.cli import main


def test_demo_explains_the_three_domains(capsys):
    assert main(["demo", "--episodes", "2", "--seed", "3"]) == 0
    out = capsys.readouterr().out
    for name in ("gridworld:", "pst:", "helicopter:"):
        assert name in out
    assert out.count("    sub-actions:") == 3
    assert out.count("episode 1:") == 3 and out.count("episode 2:") == 3
    words = " ".join(out.split())  # lines are wrapped
    assert "vertical (up/stay/down)" in words and "uav3 (retreat/loiter/advance)" in words
    assert "marl-ros launch" in out


def test_demo_is_reproducible_and_can_pick_a_domain(capsys):
    main(["demo", "--domain", "pst", "--seed", "5"])
    first = capsys.readouterr().out
    main(["demo", "--domain", "pst", "--seed", "5"])
    assert capsys.readouterr().out == first
    assert "pst:" in first and "gridworld:" not in first


def test_demo_refuses_bad_arguments(capsys):
    assert main(["demo", "--seed", "-1"]) == 2
    assert "--seed must be a non-negative integer" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        main(["demo", "--episodes", "0"])
    assert err.value.code == 2
