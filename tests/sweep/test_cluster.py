"""A 2-node Ray cluster on 127.0.0.1 (`ray start --head` plus a second `ray start --address` node, 1 CPU each):
`swarmctl sweep --address` spreads the trials over both nodes. Slow (two Ray nodes take ~15 s to start here).

Every process this test starts is stopped by its process group (each `ray start` runs in a session of its own,
and the daemons it leaves keep that group) and by the temp dir in its command line; nothing else is touched."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
from swarmctl_testing.sweeps import write_sweep
from typer.testing import CliRunner

from swarmctl.cli.app import app

pytestmark = pytest.mark.slow
RAY_CLI = [sys.executable, "-m", "ray.scripts.scripts"]
"""`ray` itself, run by this interpreter (the venv's `bin/ray` may live in another venv whose packages it reads)."""


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _ours(temp_dir: Path, pgids: set[int]) -> list[int]:
    """Live (not zombie) processes in one of our groups or naming our temp dir."""
    out = []
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            status = (p / "status").read_text()
            pgid = os.getpgid(int(p.name))
        except (OSError, ProcessLookupError):
            continue
        if "\nState:\tZ" in status:
            continue
        if pgid in pgids or str(temp_dir) in cmd:
            out.append(int(p.name))
    return out


def _stop(temp_dir: Path, pgids: set[int]) -> None:
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pgid in pgids:
            try:
                os.killpg(pgid, sig)
            except ProcessLookupError:
                pass
        for pid in _ours(temp_dir, pgids):
            try:
                os.kill(pid, sig)
            except ProcessLookupError:
                pass
        end = time.monotonic() + 10
        while time.monotonic() < end and _ours(temp_dir, pgids):
            time.sleep(0.3)


def _start(args: list[str], pgids: set[int]) -> None:
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    proc = subprocess.Popen([*RAY_CLI, "start", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            start_new_session=True, env=env)
    pgids.add(proc.pid)
    out, _ = proc.communicate(timeout=120)
    assert proc.returncode == 0, out.decode(errors="replace")


def test_trials_spread_over_both_nodes_of_a_two_node_cluster(tmp_path):
    temp_dir = Path("/tmp") / f"swarmctl-ray-{os.getpid()}"  # short: Ray's socket paths must fit 107 bytes
    port = _free_port()
    pgids: set[int] = set()
    try:
        _start(["--head", "--port", str(port), "--num-cpus", "1", "--temp-dir", str(temp_dir),
                "--include-dashboard=false", "--disable-usage-stats"], pgids)
        _start(["--address", f"127.0.0.1:{port}", "--num-cpus", "1"], pgids)
        path = write_sweep(tmp_path, name="cluster", parameters={"training.gamma": {"grid": [0.8, 0.85, 0.9]}},
                           seeds=[0])
        out = tmp_path / "out"
        r = CliRunner().invoke(app, ["sweep", str(path), "--out", str(out), "--address", f"127.0.0.1:{port}"],
                               env={"COLUMNS": "200"})
        assert r.exit_code == 0, r.output
        assert "2 node(s), 2 CPUs" in r.output
        lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
        assert len(lines) == 3 and all(x["status"] == "ok" for x in lines)
        assert len({x["node"]["id"] for x in lines}) == 2  # both nodes ran trials
    finally:
        _stop(temp_dir, pgids)
    assert not _ours(temp_dir, pgids), "Ray processes left running"
