"""Shared fixtures. ROS tests get their own ROS_DOMAIN_ID (localhost discovery only) through
`ros_env`, so runs on one machine never see each other's nodes."""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from marl_ros.procs import DomainLease


@pytest.fixture
def ros_env() -> Iterator[dict[str, str]]:
    """Environment for child processes on a private, localhost-only ROS graph."""
    with DomainLease() as lease:
        yield lease.env
