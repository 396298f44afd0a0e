"""Helpers for the onboard-agent tests: ``Agents`` (one ``swarmctl agent`` subprocess per drone, stopped by PID),
flight-log readers, the test mission and the start command. Imported as ``swarmctl_testing.agents``."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
SPEEDUP = 8.0
"""Vehicle time runs this much faster than wall time in the agent tests."""
SECRET = "agent-test-secret-0123456789abcdef"
TELEMETRY_TIMEOUT_S = 4.0
"""The test mission's safety.telemetry_timeout_s (vehicle s; 0.5 s of wall time at SPEEDUP), as the fly tests."""
HOLD_GRACE_S = 3.0


def write_mission(tmp_path: Path, name: str = "agent-test", **safety) -> Path:
    """The triangle with test-sized safety timeouts (vehicle seconds) and the paper's formation rule (the first
    step inside counts)."""
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"] = name
    raw["safety"] = {"telemetry_timeout_s": TELEMETRY_TIMEOUT_S, "hold_grace_s": HOLD_GRACE_S, **safety}
    raw["training"] = {**raw.get("training", {}), "success_hold_s": 0.0}
    path = tmp_path / f"{name}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


ENV = {**{k: v for k, v in os.environ.items() if k != "SWARMCTL_MAVSDK_LOG"}, "PYTHONFAULTHANDLER": "1",
       "SWARMCTL_CMD_SECRET": SECRET}


def read_log(path: Path) -> list[dict]:
    if not path.exists():
        return []
    return [json.loads(ln) for ln in path.read_text().splitlines() if ln.strip().endswith("}")]


def events(path: Path, kind: str | None = None) -> list[dict]:
    return [r for r in read_log(path) if r.get("type") == "event" and (kind is None or r.get("kind") == kind)]


@dataclass
class Agents:
    """``swarmctl agent`` subprocesses, one per drone of a fleet."""

    mission_path: Path
    workdir: Path
    procs: dict[int, subprocess.Popen] = field(default_factory=dict)

    def log(self, i: int) -> Path:
        return self.workdir / f"uav_{i}.jsonl"

    def stderr(self, i: int) -> str:
        p = self.workdir / f"uav_{i}.stderr"
        return p.read_text(errors="replace") if p.exists() else ""

    def start(self, fleet, mqtt_url: str, *extra: str, ids: tuple[int, ...] = (0, 1, 2)) -> None:
        urls = {inst.drone_id: inst.mavsdk_url for inst in fleet.state.instances}
        for i in ids:
            argv = [sys.executable, "-m", "swarmctl", "agent", str(self.mission_path), "--drone-id", str(i),
                    "--connect", urls[i], "--mqtt", mqtt_url, "--speedup", str(fleet.state.speedup),
                    "--log", str(self.log(i)), *extra]
            out = open(self.workdir / f"uav_{i}.stdout", "w")  # noqa: SIM115 - closed with the process
            err = open(self.workdir / f"uav_{i}.stderr", "w")  # noqa: SIM115
            self.procs[i] = subprocess.Popen(argv, stdout=out, stderr=err, cwd=self.workdir, env=ENV,
                                             start_new_session=True)

    def wait_listening(self, timeout_s: float = 60.0) -> None:
        """Until every agent subscribed to operator commands (it then waits on the ground for start)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all("listening for operator commands" in self.stderr(i) for i in self.procs):
                return
            for i, p in self.procs.items():
                if p.poll() is not None:
                    raise AssertionError(f"uav_{i} exited early ({p.returncode}):\n{self.stderr(i)[-3000:]}")
            time.sleep(0.1)
        raise AssertionError("agents not listening: " + "; ".join(self.stderr(i)[-500:] for i in self.procs))

    def wait_event(self, i: int, pred, timeout_s: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for ev in events(self.log(i)):
                if pred(ev):
                    return ev
            time.sleep(0.05)
        raise AssertionError(f"uav_{i}: no such event in {self.log(i)}:\n"
                             + "\n".join(json.dumps(e) for e in events(self.log(i))[-15:]))

    def wait_exit(self, timeout_s: float = 90.0) -> dict[int, int]:
        deadline = time.monotonic() + timeout_s
        for i, p in self.procs.items():
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.send_signal(signal.SIGABRT)  # faulthandler: the stacks go to its stderr
                p.wait(10)
                raise AssertionError(f"uav_{i} hung:\n{self.stderr(i)[-6000:]}") from None
        return {i: p.returncode for i, p in self.procs.items()}

    def summary(self, i: int) -> dict:
        lines = [ln for ln in (self.workdir / f"uav_{i}.stdout").read_text().splitlines() if ln.strip()]
        assert lines, f"uav_{i}: no stdout; stderr:\n{self.stderr(i)[-3000:]}"
        return json.loads(lines[-1])

    def stop_all(self) -> None:
        """SIGKILL whatever still runs (by PID, its own session) and check every agent is gone."""
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)
        for i, p in self.procs.items():
            assert p.poll() is not None, f"uav_{i} (pid {p.pid}) still running"


def send_start(broker, mission: str, start_in_s: float = 3.0, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "swarmctl", "mqtt-command", mission, "start",
                           "--mqtt", broker.url("operator"), "--start-in-s", str(start_in_s), "--wait-s", "5"],
                          capture_output=True, text=True, timeout=60, env=ENV, cwd=REPO, **kw)


async def send_and_collect_acks(cfg, mission: str, payload: bytes, n: int = 3, wait_s: float = 5.0) -> list[dict]:
    """Publish a signed command and return the acknowledgements carrying its nonce (up to ``n``, one per agent,
    or whatever came within ``wait_s``)."""
    import asyncio

    import aiomqtt

    from swarmctl.telemetry.mqtt import client_kwargs

    nonce = json.loads(payload)["nonce"]
    topics = cfg.topics(mission)
    out: list[dict] = []
    async with aiomqtt.Client(**client_kwargs(cfg), timeout=5.0) as client:
        await client.subscribe(topics.ack, qos=1)
        await client.publish(topics.cmd, payload, qos=1)
        try:
            async with asyncio.timeout(wait_s):
                async for message in client.messages:
                    ack = json.loads(message.payload)
                    if ack.get("nonce") == nonce:
                        out.append(ack)
                        if len(out) >= n:
                            break
        except TimeoutError:
            pass
    return out
