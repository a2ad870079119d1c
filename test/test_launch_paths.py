"""`marl-ros launch` checks its paths before anything starts: a recording inside the run's own
--out folder is fine even before the run makes that folder (what `make run` does); one in a
folder that does not exist is refused naming it."""

from __future__ import annotations

import argparse

import pytest

from marl_ros.errors import UserError
from marl_ros.ros.launch import checked_paths


def launch_args(**given: object) -> argparse.Namespace:
    base = {"out": None, "domain": "gridworld", "params_file": None, "respawn": 0,
            "record": None}
    return argparse.Namespace(**{**base, **given})


def test_recording_into_the_new_out_folder_is_accepted(tmp_path):
    out = tmp_path / "runs" / "make-run-1"
    got_out, record = checked_paths(launch_args(out=str(out), record=str(out / "run.mcap")))
    assert got_out == out and record == out / "run.mcap"
    assert not out.exists()  # checked, not made


def test_recording_into_a_missing_folder_is_refused(tmp_path):
    with pytest.raises(UserError, match="nothere.*does not exist"):
        checked_paths(launch_args(out=str(tmp_path / "run"),
                                  record=str(tmp_path / "nothere" / "run.mcap")))
