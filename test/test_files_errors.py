"""Files that the system refuses, with the real refusals: `inspect --repair` on a full disk (a
tmpfs mounted in a private mount namespace, `unshare`, filled with dd), under a file-size limit
(RLIMIT_FSIZE set in the child: EFBIG), and without write permission (EACCES); an unreadable
recording in inspect, repair, replay, plot and learn-offline. Each is one line on stderr, exit
status 2, no traceback, and nothing left behind.

The tests run as root here, and root reads and writes whatever the mode bits say. So a child
that must be refused runs without CAP_DAC_OVERRIDE and CAP_DAC_READ_SEARCH (`setpriv` drops them
from its bounding set; root then obeys the mode bits as the owner does); as another user the
command runs as it is."""

from __future__ import annotations

import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from cli_helpers import run_all

from marl_ros.recording.mcap_io import RecordingWriter, open_recording, repair

CLI = [sys.executable, "-m", "marl_ros.cli"]


def unprivileged(cmd: list[str]) -> list[str]:
    """`cmd` run so that the mode bits of files apply to it (see the module docstring)."""
    if os.geteuid() != 0:
        return cmd
    return ["setpriv", "--bounding-set=-dac_override,-dac_read_search", *cmd]


def interrupted_recording(path: Path, messages: int = 600) -> int:
    """A recording of incompressible messages whose end is cut off (a killed recorder): its
    complete chunks are repairable; returns its size."""
    rng = np.random.default_rng(0)
    writer = RecordingWriter(path, chunk_size=4096)
    channel = writer.add_topic("/noise", "std_msgs/msg/String")
    for k in range(messages):
        writer.write(channel, 10**9 + k, rng.bytes(200))
    writer.close()
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size - 300)
    return size - 300


def assert_one_line_refusal(proc: subprocess.CompletedProcess[str], *words: str) -> None:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    for word in words:
        assert word in lines[0], lines[0]


def test_repair_on_a_full_disk_leaves_nothing_and_says_so(tmp_path):
    source = tmp_path / "cut.mcap"
    size = interrupted_recording(source)
    disk = tmp_path / "disk"
    disk.mkdir()
    # the tmpfs holds the cut file and a little more, not its repaired copy as well
    script = (f'mount -t tmpfs -o size={size + 64 * 1024} tmpfs "{disk}" && '
              f'cp "{source}" "{disk}/cut.mcap" && '
              f'{" ".join(CLI)} inspect --repair "{disk}/cut.mcap"; echo "status $?" >&2; '
              f'ls -A "{disk}"; cmp -s "{source}" "{disk}/cut.mcap" && echo unchanged')
    proc = subprocess.run(["unshare", "--mount", "--map-root-user", "sh", "-c", script],
                          capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert lines[-1] == "status 2", proc.stderr
    assert len(lines) == 2 and "No space left on device" in lines[0], proc.stderr
    assert "nothing written" in lines[0] and "cut.mcap is unchanged" in lines[0]
    assert proc.stdout.split() == ["cut.mcap", "unchanged"]  # no temporary file left


def test_repair_under_a_file_size_limit_and_without_permission(tmp_path):
    source = tmp_path / "cut.mcap"
    interrupted_recording(source)
    original = source.read_bytes()
    locked = tmp_path / "locked"
    locked.mkdir()
    shutil.copy(source, locked / "cut.mcap")
    locked.chmod(0o555)  # the temporary file cannot be created beside the target

    def limit_file_size() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (32 * 1024, 32 * 1024))

    out = tmp_path / "repaired.mcap"
    too_big = subprocess.Popen([*CLI, "inspect", "--repair", str(source), "-o", str(out)],
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               preexec_fn=limit_file_size)
    refused = subprocess.run(unprivileged([*CLI, "inspect", "--repair",
                                           str(locked / "cut.mcap")]),
                             capture_output=True, text=True, timeout=60)
    stdout, stderr = too_big.communicate(timeout=60)
    too_big = subprocess.CompletedProcess(too_big.args, too_big.returncode, stdout, stderr)
    locked.chmod(0o755)
    assert_one_line_refusal(too_big, "File too large", "nothing written", str(out))
    assert_one_line_refusal(refused, "Permission denied", "nothing written", str(locked))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mcap", "locked"]
    assert [p.name for p in locked.iterdir()] == ["cut.mcap"]
    # and with room to write, -o writes the repaired copy and leaves the original alone
    (report,) = repair(source, out)
    assert report.path == out and report.messages > 0 and source.read_bytes() == original
    assert open_recording(out).message_count == report.messages


def test_an_unreadable_recording_is_one_line_everywhere(tmp_path, ros_env):
    path = tmp_path / "secret.mcap"
    interrupted_recording(path)
    complete = tmp_path / "complete.mcap"
    writer = RecordingWriter(complete)
    writer.add_topic("/noise", "std_msgs/msg/String")
    writer.close()
    path.chmod(0)
    complete.chmod(0)
    commands = [
        [*CLI, "inspect", str(complete)],
        [*CLI, "inspect", "--repair", str(path)],
        [*CLI, "replay", str(complete)],
        [*CLI, "plot", str(complete), "--out", str(tmp_path / "figures")],
        [*CLI, "learn-offline", str(complete), "--out", str(tmp_path / "model.npz")],
    ]
    results = run_all([unprivileged(c) for c in commands], env=ros_env)
    for cmd, proc in zip(commands, results, strict=True):
        assert_one_line_refusal(proc, "cannot read", "Permission denied"), cmd
