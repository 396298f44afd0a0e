"""Onboard agents on real ArduCopter SITL: three ``swarmctl agent`` processes, each on its own SITL instance
(``swarmctl sitl-up --binary``), one mosquitto, no ground process in the control loop. The figures in
docs/onboard.md ("Measured") come from this script:

    .venv/bin/python benchmarks/agents_sitl.py --binary /path/to/arducopter [--policy runs/triangle/policy.npz]

Three scenarios, each on a freshly launched swarm (sitl-up, then sitl-down):

- ``formation``: start, formation, hold, land. Prints the outcome, the time to formation, the peers' state
  ages at the moment of use (pooled over the three agents' policy steps, vehicle seconds) against the control
  period, and the CPU each agent process used during its policy phase (utime + stime over wall time, all its
  threads: policy, safety monitor, MAVSDK, MQTT), as a share of one core.
- ``broker``: the broker is SIGKILLed mid-formation. Prints, per agent, the wall time from the kill to its first
  hold and to its landing command, and whether it landed.
- ``sigkill``: agent uav_2 is SIGKILLed mid-formation. Prints its copter's reaction seen on its SITL status
  port (stopped: speed below 0.2 m/s; GCS failsafe: mode LAND; disarmed on the ground) and the peers' hold and
  land times, all from the kill (wall seconds).

Wall times come from polling the flight logs every 20 ms (``soak.LogTail``), so they carry up to 20 ms of
polling delay. At ``--speedup 1`` wall seconds are vehicle seconds.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml
from soak import Broker, LogTail, Swarm, free_base_port

REPO = Path(__file__).resolve().parents[1]
SECRET = "agents-sitl-benchmark-secret-0123456789"
ENV = {**os.environ, "SWARMCTL_CMD_SECRET": SECRET, "SWARMCTL_MQTT_URL": ""}


def clock_ticks() -> int:
    return os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    """utime + stime of a process (all its threads), seconds."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / clock_ticks()


class Agents:
    def __init__(self, mission: Path, swarm: Swarm, mqtt: str, workdir: Path, policy: str, speedup: float,
                 hold_s: float) -> None:
        self.workdir = workdir
        state = json.loads((swarm.run_dir / "state.json").read_text())
        urls = {int(i["drone_id"]): i["mavsdk_url"] for i in state["instances"]}
        self.procs: dict[int, subprocess.Popen] = {}
        self.tails: dict[int, LogTail] = {}
        for i in sorted(urls):
            log = workdir / f"uav_{i}.jsonl"
            argv = [sys.executable, "-m", "swarmctl", "agent", str(mission), "--drone-id", str(i), "--connect",
                    urls[i], "--mqtt", mqtt, "--policy", policy, "--speedup", f"{speedup:g}", "--hold-s",
                    f"{hold_s:g}", "--max-steps", "400", "--log", str(log)]
            with (workdir / f"uav_{i}.out").open("w") as out, (workdir / f"uav_{i}.err").open("w") as err:
                self.procs[i] = subprocess.Popen(argv, stdout=out, stderr=err, cwd=REPO, env=ENV,
                                                 start_new_session=True)
            self.tails[i] = LogTail(log)

    def err(self, i: int) -> str:
        return (self.workdir / f"uav_{i}.err").read_text(errors="replace")

    def poll(self) -> None:
        for t in self.tails.values():
            t.poll()

    def wait_listening(self, timeout_s: float = 300.0) -> None:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if all("listening for operator commands" in self.err(i) for i in self.procs):
                return
            for i, p in self.procs.items():
                if p.poll() is not None:
                    raise SystemExit(f"uav_{i} exited ({p.returncode}): {self.err(i)[-2000:]}")
            time.sleep(0.2)
        raise SystemExit("agents never listened for commands")

    def first(self, i: int, pred, after: float = -math.inf) -> float | None:
        return next((t for t, o in self.tails[i].lines if t >= after and o.get("type") == "event" and pred(o)), None)

    def summary(self, i: int) -> dict:
        lines = [ln for ln in (self.workdir / f"uav_{i}.out").read_text().splitlines() if ln.strip()]
        try:
            return json.loads(lines[-1]) if lines else {}
        except json.JSONDecodeError:  # a SIGKILLed agent prints no summary
            return {}

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)


class VehicleWatch:
    """Follows one SITL instance on its status port with pymavlink (heartbeats: mode, armed; GLOBAL_POSITION_INT at
    10 Hz, asked for on that link: the horizontal speed), in a thread; samples are (monotonic s, mode number,
    armed, speed m/s or None)."""

    def __init__(self, port: int, sysid: int) -> None:
        import threading

        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.conn = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=250, source_component=191)
        self.sysid = sysid
        self.samples: list[tuple[float, int | None, bool | None, float | None]] = []
        self.texts: list[tuple[float, str]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav

        mode: int | None = None
        armed: bool | None = None
        asked = False
        while not self._stop.is_set():
            m = self.conn.recv_match(blocking=True, timeout=0.1)
            if m is None or m.get_srcSystem() != self.sysid:
                continue
            now = time.monotonic()
            kind = m.get_type()
            if kind == "HEARTBEAT":
                mode, armed = int(m.custom_mode), bool(m.base_mode & mav.MAV_MODE_FLAG_SAFETY_ARMED)
                self.samples.append((now, mode, armed, None))
                if not asked:
                    asked = True
                    self.conn.mav.command_long_send(self.sysid, 1, mav.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                    mav.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 100_000, 0, 0, 0, 0, 0)
            elif kind == "GLOBAL_POSITION_INT":
                self.samples.append((now, mode, armed, math.hypot(m.vx, m.vy) / 100.0))
            elif kind == "STATUSTEXT":
                self.texts.append((now, str(m.text)))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2)
        self.conn.close()


def send_start(mission_name: str, mqtt: str, start_in_s: float) -> None:
    p = subprocess.run([sys.executable, "-m", "swarmctl", "mqtt-command", mission_name, "start",
                        "--mqtt", mqtt, "--start-in-s", f"{start_in_s:g}", "--wait-s", "10"],
                       capture_output=True, text=True, timeout=60, cwd=REPO, env=ENV)
    if p.returncode != 0:
        raise SystemExit(f"start not accepted ({p.returncode}): {p.stderr}")


def peer_ages(agents: Agents) -> np.ndarray:
    out = []
    for i, tail in agents.tails.items():
        for _, o in tail.lines:
            if o.get("type") == "step" and o.get("phase") == "policy":
                out.extend(a for j, a in enumerate(o["telemetry_age_s"]) if j != i and a is not None)
    return np.asarray(out, dtype=np.float64)


async def run_scenario(name: str, args: argparse.Namespace, mission: Path, mission_name: str, period_s: float,
                       workdir: Path) -> dict:
    wd = workdir / name
    wd.mkdir(parents=True)
    swarm = Swarm(mission, wd / "sitl", args.speedup, args.binary, 3, free_base_port(3), random.randrange(10, 60))
    broker = Broker(wd)
    broker.start()
    mqtt = f"mqtt://127.0.0.1:{broker.port}/swarmctl"
    swarm.up()
    agents = Agents(mission, swarm, mqtt, wd, args.policy, args.speedup, args.hold_s)
    result: dict = {"scenario": name}
    watch: VehicleWatch | None = None
    try:
        agents.wait_listening()
        send_start(mission_name, mqtt, args.start_in_s)
        cpu0: dict[int, tuple[float, float]] = {}
        cpu1: dict[int, tuple[float, float]] = {}
        t_fault: float | None = None
        while any(p.poll() is None for p in agents.procs.values()):
            agents.poll()
            now = time.monotonic()
            for i, p in agents.procs.items():
                if p.poll() is None and i not in cpu0 and agents.first(i, lambda o: o["kind"] == "formation"):
                    cpu0[i] = (now, cpu_s(p.pid))
                if p.poll() is None and i in cpu0 and i not in cpu1 and agents.first(
                        i, lambda o: o["kind"] in ("formed", "land", "hold", "trip")):
                    cpu1[i] = (now, cpu_s(p.pid))
            began = [agents.first(i, lambda o: o["kind"] == "formation") for i in agents.procs]
            ready = all(b is not None for b in began)
            if name != "formation" and t_fault is None and ready \
                    and now >= max(b for b in began if b is not None) + args.fault_after_s:
                if name == "broker":
                    t_fault = time.monotonic()
                    broker.kill()
                else:
                    watch = VehicleWatch(swarm.status_ports()[2], 3)
                    await asyncio.sleep(1.5)  # its first heartbeat, and the 10 Hz position stream
                    t_fault = time.monotonic()
                    os.killpg(agents.procs[2].pid, signal.SIGKILL)
            if watch is not None and t_fault is not None and any(
                    t > t_fault and armed is False for t, _, armed, _ in watch.samples):
                watch.close()
            await asyncio.sleep(0.02)
        agents.poll()
        while watch is not None and t_fault is not None and time.monotonic() - t_fault < 90 and not any(
                t > t_fault and armed is False for t, _, armed, _ in watch.samples):
            await asyncio.sleep(0.1)  # the victim lands on its own, after its peers may have
        result["exit_codes"] = {i: p.returncode for i, p in agents.procs.items()}
        sums = {i: agents.summary(i) for i in agents.procs}
        result["outcomes"] = {i: s.get("outcome") for i, s in sums.items()}
        result["landed"] = {i: s.get("landed") for i, s in sums.items()}
        if name == "formation":
            ages = peer_ages(agents)
            result["time_to_formation_s"] = {i: s.get("time_to_formation_s") for i, s in sums.items()}
            result["min_separation_m"] = {i: s.get("min_separation_m") for i, s in sums.items()}
            result["peer_age_s"] = {"n": int(ages.size), "p50": round(float(np.percentile(ages, 50)), 4),
                                    "p95": round(float(np.percentile(ages, 95)), 4),
                                    "max": round(float(ages.max()), 4), "control_period_s": period_s}
            result["policy_ms_per_step"] = {i: s.get("policy_ms_per_step") for i, s in sums.items()}
            result["cpu_share_of_one_core"] = {
                i: round((cpu1[i][1] - cpu0[i][1]) / (cpu1[i][0] - cpu0[i][0]), 3)
                for i in agents.procs if i in cpu0 and i in cpu1 and cpu1[i][0] > cpu0[i][0]}
        else:
            assert t_fault is not None
            peers = (0, 1, 2) if name == "broker" else (0, 1)
            result["hold_after_s"] = {
                i: _rel(agents.first(i, lambda o: o["kind"] == "hold", t_fault), t_fault) for i in peers}
            result["land_after_s"] = {
                i: _rel(agents.first(i, lambda o: o["kind"] == "land", t_fault), t_fault) for i in peers}
            result["trips"] = {i: sums[i].get("trips", [])[:3] for i in peers}
        if name == "sigkill":
            assert watch is not None and t_fault is not None
            result["victim"] = _victim_times(watch, t_fault)
    finally:
        if watch is not None:
            watch.close()
        agents.kill_all()
        swarm.down()
        broker.stop()
    return result


def _rel(t: float | None, t0: float) -> float | None:
    return None if t is None else round(t - t0, 3)


def _victim_times(watch: VehicleWatch, t_fault: float) -> dict:
    """From the victim's samples after the kill: its speed then, when it was stopped (below 0.2 m/s), when it
    switched mode (GUIDED 4 -> LAND 9: the GCS failsafe) and when it disarmed; "GCS Failsafe" from its texts."""
    after = [(round(t - t_fault, 3), mode, armed, v) for t, mode, armed, v in watch.samples if t >= t_fault]
    speeds = [(t, v) for t, _, _, v in after if v is not None]
    modes: list[tuple[float, int | None]] = []
    for t, mode, _, _ in after:
        if mode is not None and (not modes or modes[-1][1] != mode):
            modes.append((t, mode))
    return {
        "speed_at_kill_m_s": speeds[0][1] if speeds else None,
        "stopped_s": next((t for t, v in speeds if v < 0.2), None),
        "modes": modes,
        "land_mode_s": next((t for t, m in modes if m == 9), None),
        "disarmed_s": next((t for t, _, armed, _ in after if armed is False), None),
        "gcs_failsafe_text_s": next((round(t - t_fault, 3) for t, txt in watch.texts
                                     if t >= t_fault and "GCS Failsafe" in txt), None),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--binary", type=Path, default=os.environ.get("SWARMCTL_SITL_BINARY"), required=False)
    ap.add_argument("--policy", default="greedy")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--hold-s", type=float, default=5.0)
    ap.add_argument("--start-in-s", type=float, default=25.0, help="start time after the start command")
    ap.add_argument("--fault-after-s", type=float, default=2.0, help="fault this long after the formation began")
    ap.add_argument("--scenarios", default="formation,broker,sigkill")
    ap.add_argument("--work-dir", type=Path, default=None)
    args = ap.parse_args()
    if args.binary is None:
        raise SystemExit("agents_sitl: --binary PATH (or $SWARMCTL_SITL_BINARY) to an arducopter SITL binary")
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    mission_name = raw["name"]
    workdir = args.work_dir or Path(tempfile.mkdtemp(prefix="agents-sitl-"))
    mission = workdir / "triangle.yaml"
    workdir.mkdir(parents=True, exist_ok=True)
    mission.write_text(yaml.safe_dump(raw))
    version = subprocess.run([str(args.binary), "--help"], capture_output=True, text=True, timeout=30)
    print(json.dumps({"binary": str(args.binary), "speedup": args.speedup, "policy": args.policy,
                      "work_dir": str(workdir), "help_head": version.stdout.splitlines()[:1]}), flush=True)
    for name in args.scenarios.split(","):
        out = asyncio.run(run_scenario(name, args, mission, mission_name, float(raw["control_period_s"]), workdir))
        print(json.dumps(out), flush=True)


if __name__ == "__main__":
    main()
