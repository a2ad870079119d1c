import os
import subprocess
import sys

import pytest

from marl_ros.ros.procs import DomainLease, spawn, stop, wait_for


def test_domain_leases_are_exclusive():
    with DomainLease() as first, DomainLease() as second:
        assert first.domain_id != second.domain_id
        assert first.env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"
        assert first.env["ROS_DOMAIN_ID"] == str(first.domain_id)


def test_wait_for_returns_value_and_times_out():
    assert wait_for(lambda: 3, timeout=1.0, what="a number") == 3
    with pytest.raises(TimeoutError, match="the impossible"):
        wait_for(lambda: False, timeout=0.1, what="the impossible")


def test_stop_reaches_the_whole_process_group():
    proc = spawn([sys.executable, "-c", "import time; time.sleep(60)"], env=dict(os.environ))
    assert stop(proc, timeout=5.0) != 0
    assert proc.poll() is not None
    assert subprocess.run([sys.executable, "-c", "pass"]).returncode == 0
