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
        return json.loads(lines[-1]) if lines else {}

    def kill_all(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(10)


def send_start(mission_name: str, mqtt: str, start_in_s: float) -> None:
    p = subprocess.run([sys.executable, "-m", "swarmctl", "mqtt-command", "start", "--mission", mission_name,
                        "--mqtt", mqtt, "--start-in", f"{start_in_s:g}", "--wait", "10"],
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
    from swarmctl.sitl.probe import StatusLink

    wd = workdir / name
    wd.mkdir(parents=True)
    swarm = Swarm(mission, wd / "sitl", args.speedup, args.binary, 3, free_base_port(3), random.randrange(10, 60))
    broker = Broker(wd)
    broker.start()
    mqtt = f"mqtt://127.0.0.1:{broker.port}/swarmctl"
    swarm.up()
    agents = Agents(mission, swarm, mqtt, wd, args.policy, args.speedup, args.hold_s)
    result: dict = {"scenario": name}
    status_link: StatusLink | None = None
    try:
        agents.wait_listening()
        send_start(mission_name, mqtt, args.start_in_s)
        cpu0: dict[int, tuple[float, float]] = {}
        cpu1: dict[int, tuple[float, float]] = {}
        t_fault: float | None = None
        victim_watch: list[tuple[float, str | None, bool, tuple]] = []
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
                    status_link = await StatusLink.open(swarm.status_ports()[2], "uav_2")
                    await asyncio.sleep(0.3)  # its first samples
                    t_fault = time.monotonic()
                    os.killpg(agents.procs[2].pid, signal.SIGKILL)
            if status_link is not None and t_fault is not None:
                s = status_link.snapshot
                victim_watch.append((now - t_fault, s.mode, s.armed, (s.lat_deg, s.lon_deg)))
                if not s.armed and now - t_fault > 1.0:
                    status_link.close()
                    status_link = None
            await asyncio.sleep(0.02)
        agents.poll()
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
            result["victim"] = _victim_times(victim_watch)
    finally:
        if status_link is not None:
            status_link.close()
        agents.kill_all()
        swarm.down()
        broker.stop()
    return result


def _rel(t: float | None, t0: float) -> float | None:
    return None if t is None else round(t - t0, 3)


def _victim_times(watch: list[tuple[float, str | None, bool, tuple]]) -> dict:
    """From the victim's status samples: when it stopped (speed < 0.2 m/s from its positions), when it switched to
    LAND (the GCS failsafe), when it disarmed."""
    out: dict = {"stopped_s": None, "land_mode_s": None, "disarmed_s": None, "modes": []}
    prev = None
    for t, mode, armed, (lat, lon) in watch:
        if mode and (not out["modes"] or out["modes"][-1][1] != mode):
            out["modes"].append((round(t, 3), mode))
        if prev is not None and lat is not None and prev[1] is not None and t > prev[0]:
            dn = (lat - prev[1]) * 111_320.0
            de = (lon - prev[2]) * 111_320.0 * math.cos(math.radians(lat))
            if out["stopped_s"] is None and t > 0 and math.hypot(dn, de) / (t - prev[0]) < 0.2 and t - prev[0] > 0.15:
                out["stopped_s"] = round(t, 3)
        if lat is not None and (prev is None or t - prev[0] >= 0.2):
            prev = (t, lat, lon)
        if out["land_mode_s"] is None and mode == "LAND":
            out["land_mode_s"] = round(t, 3)
        if out["disarmed_s"] is None and t > 0 and not armed:
            out["disarmed_s"] = round(t, 3)
    return out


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
