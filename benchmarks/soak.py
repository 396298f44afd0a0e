"""Fault soak: back-to-back ``swarmctl fly`` flights on one swarm, each with a random fault at a random time.

    .venv/bin/python benchmarks/soak.py [MISSION] [--flights 50] [--binary ARDUCOPTER] [--speedup 8]
        [--seed 0] [--faults kill_vehicle,stop_vehicle,...] [--schedule random|cycle] [--work-dir DIR]
        [--out soak.jsonl]
    .venv/bin/python benchmarks/soak.py --report soak.jsonl     # the per-fault table docs/reliability.md shows

It starts what a user would, as real processes, and only those (everything is stopped by PID at the end):

- a swarm with ``swarmctl sitl-up --detach`` (the MAVLink surrogate copters, or real ArduCopter with
  ``--binary``);
- a real mosquitto broker on 127.0.0.1, and a TCP relay in front of it that the flights' telemetry goes
  through (so the soak can cut the MQTT link without touching the broker), plus a subscriber that timestamps
  every drone state the flights publish;
- one ``swarmctl fly --policy greedy --mqtt ...`` per flight (the flights after the first fly back to the
  starts, ``--start-tolerance-m 30``).

The first flight is clean. Each later flight draws one fault (``--schedule random``, seeded; or ``cycle`` through
``--faults`` in order) and a time, uniform over the last clean flight's span from the ``takeoff`` event to
the ``land`` event, so faults hit arming, takeoff, transit, the policy and the hold:

- ``none``: nothing; expects exit 0.
- ``kill_vehicle``: SIGKILL one copter's process group (a random drone); expects exit 4.
- ``stop_vehicle``: SIGSTOP one copter's process group, SIGCONT once ``fly`` has exited; expects exit 4.
- ``broker_restart``: SIGKILL the broker, start it again 1 s (wall) later on the same port; expects exit 0.
- ``mqtt_drop``: the relay drops the flight's MQTT connection and refuses it for 2 s; expects exit 0.
- ``sigint``: SIGINT to ``fly`` (Ctrl-C); expects exit 130.

A fault drawn for a time after ``fly`` has already ended is reported with ``"applied": false``. The expected
codes follow the phase (docs/safety.md): a copter lost in a flight that still reaches the formation is exit 4
if the hold grace runs out first, else 3 (the flight ends on time with that drone not confirmed landed); after the ``land``
event a lost copter is exit 3, and SIGINT is ignored (the landing goes on, exit 0); after ``landed`` nothing
changes the outcome. After a vehicle
fault the swarm is relaunched (``sitl-down``, ``sitl-up``) before the next flight; the line says so
(``relaunched``). SITL's simulated batteries run down over many flights and ``fly``'s preflight then refuses
them (exit 3, nothing armed): the soak relaunches the swarm, as an operator would swap batteries, and flies
that flight again (``recharged``).

One JSON line per flight::

    {"benchmark": "soak", "flight": k, "fault": ..., "applied": bool, "fault_at_s": wall s after takeoff,
     "phase": the flight-log event before the fault, "victim": "uav_i"|null, "outcome": ..., "exit_code": ...,
     "expected_exit_codes": [...], "landed_or_dead": bool, "drones_left_flying": n, "log_complete": bool,
     "tracebacks": n, "leaked_processes": n, "leaked_ports": n, "detect_wall_s": x|null,
     "detect_vehicle_s": x|null, "telemetry_gap_s": x|null, "relaunched": bool, "recharged": bool, "wall_s": x}

then a summary line (``"summary": true``) with the totals and, per fault, the mean and max detection time.

- ``landed_or_dead``: every drone the summary reports landed, except the victim of a vehicle fault, which the
  summary reports not landed and the trips name.
- ``drones_left_flying``: after ``fly`` exits (and the stopped copter is continued), the drones that are alive
  and still armed once the swarm has had ``--settle-s`` wall seconds (a continued copter has no ground station
  and must land by its own GCS failsafe, ``FS_GCS_ENABLE``), asked with ``swarmctl sitl-status --json``.
- ``log_complete``: the flight log has its final summary record, and its exit code is the process's.
- ``leaked_processes``: processes left in ``fly``'s session after it exited (it runs in a session of its own);
  ``leaked_ports``: ``fly``'s flight-link UDP ports that cannot be bound once it has exited. The summary adds the
  swarm's and the broker's processes and every port after the final ``sitl-down``.
- ``detect_wall_s``: wall seconds from the fault to the first flight-log line that acts on it (for a vehicle
  fault a trip, hold or error naming the victim, or a step held or landed for a trip on it; for SIGINT the
  signal event); ``detect_vehicle_s`` is that times ``--speedup``.
  For the MQTT faults ``telemetry_gap_s`` is the longest time, in wall seconds, from one second before the
  fault to the end of the flight, in which the subscriber received no drone state (the outage itself plus
  the reconnect: the broker is down for 1 s, the relay refuses for 2 s).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmctl.mission import load_mission
from swarmctl.sitl.ports import probe
from swarmctl.sitl.processes import pid_alive, proc_stat

REPO = Path(__file__).resolve().parents[1]
FAULTS = ("none", "kill_vehicle", "stop_vehicle", "broker_restart", "mqtt_drop", "sigint")
EXPECTED_EXIT = {"none": 0, "kill_vehicle": 4, "stop_vehicle": 4, "broker_restart": 0, "mqtt_drop": 0, "sigint": 130}
VEHICLE_FAULTS = ("kill_vehicle", "stop_vehicle")
ACTING_EVENTS = ("trip", "hold", "signal", "land", "error")


def expected_exit(fault: str, applied: bool, phase: str | None, formed: bool) -> list[int]:
    """``fly``'s documented exit codes for a fault applied in a phase (the flight-log event seen before it),
    given whether the flight log reached the formation at all."""
    if not applied or phase == "landed":  # after ``landed`` every drone was confirmed down: nothing can change
        return [0]
    if phase in ("land", "rtl"):  # the flight's work was done; the landing is what is left
        return {"kill_vehicle": [3], "stop_vehicle": [3], "sigint": [0]}.get(fault, [0])
    if fault in VEHICLE_FAULTS and formed:
        # The formation was reached (a copter lost just before it still counts by its last position, at most
        # telemetry_timeout_s old), and the monitor holds: exit 4 if the hold grace runs out before the
        # formation hold ends, else the flight ends on time with that drone not confirmed landed: exit 3.
        return [3, 4]
    return [EXPECTED_EXIT[fault]]


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def port_free(port: int, kind: int) -> bool:
    return probe("tcp" if kind == socket.SOCK_STREAM else "udp", "127.0.0.1", port) is None


def free_base_port(n: int) -> int:
    """A base port whose flight (base+i) and status (base+100+i) UDP ports are all free."""
    rng = random.Random()
    for _ in range(500):
        base = rng.randrange(20000, 60000)
        if all(port_free(p, socket.SOCK_DGRAM) for p in [*range(base, base + n), *range(base + 100, base + 100 + n)]):
            return base
    raise SystemExit("soak: no free port range")


def session_members(sid: int) -> list[int]:
    """Live (non-zombie) processes whose session id is ``sid``."""
    return [int(d) for d in os.listdir("/proc")
            if d.isdigit() and (st := proc_stat(int(d))) is not None and st.alive and st.sid == sid]


def find_mosquitto() -> str:
    for cand in (shutil.which("mosquitto"), "/usr/sbin/mosquitto"):
        if cand and os.access(cand, os.X_OK):
            return cand
    raise SystemExit("soak: needs Debian's mosquitto (apt-get install mosquitto)")


class Broker:
    """One mosquitto we started, on a fixed port (so a restart is the same broker address)."""

    def __init__(self, workdir: Path) -> None:
        self.exe = find_mosquitto()
        self.port = free_port()
        self.workdir = workdir
        self.conf = workdir / "mosquitto.conf"
        self.conf.write_text(f"listener {self.port} 127.0.0.1\nallow_anonymous true\npersistence false\n")
        self.proc: subprocess.Popen | None = None
        self.starts = 0
        self.pids: list[int] = []

    def start(self, timeout_s: float = 5.0) -> None:
        self.starts += 1
        log = (self.workdir / f"mosquitto.{self.starts}.log").open("w")
        self.proc = subprocess.Popen([self.exe, "-c", str(self.conf)], stdout=log, stderr=subprocess.STDOUT)
        self.pids.append(self.proc.pid)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.2):
                    return
            except OSError:
                time.sleep(0.05)
        raise SystemExit(f"soak: mosquitto did not listen on 127.0.0.1:{self.port} (log {log.name})")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


class Relay:
    """A TCP relay 127.0.0.1:port -> the broker, whose connections the soak can drop (the "MQTT link")."""

    def __init__(self, broker_port: int) -> None:
        self.broker_port = broker_port
        self.listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.listener.bind(("127.0.0.1", 0))
        self.listener.listen(16)
        self.port = int(self.listener.getsockname()[1])
        self.refuse_until = 0.0
        self.lock = threading.Lock()
        self.conns: list[socket.socket] = []
        self.closed = False
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while not self.closed:
            try:
                client, _ = self.listener.accept()
            except OSError:
                return
            if time.monotonic() < self.refuse_until:
                client.close()
                continue
            try:
                upstream = socket.create_connection(("127.0.0.1", self.broker_port), timeout=1.0)
                upstream.settimeout(None)
            except OSError:
                client.close()
                continue
            with self.lock:
                self.conns += [client, upstream]
            for a, b in ((client, upstream), (upstream, client)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                dst.sendall(data)
        except OSError:
            pass
        finally:
            for s in (src, dst):
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
                s.close()

    def drop(self, refuse_s: float) -> None:
        """Cut every relayed connection and refuse new ones for ``refuse_s`` wall seconds."""
        self.refuse_until = time.monotonic() + refuse_s
        with self.lock:
            conns, self.conns = self.conns, []
        for s in conns:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def close(self) -> None:
        self.closed = True
        self.drop(0.0)
        self.listener.close()


class StateClock:
    """An MQTT subscriber (direct to the broker) that timestamps every drone state message."""

    def __init__(self, broker_port: int) -> None:
        import paho.mqtt.client as paho

        self.times: list[float] = []
        self.lock = threading.Lock()
        self.client = paho.Client(paho.CallbackAPIVersion.VERSION2, client_id=f"soak-{os.getpid()}")
        self.client.reconnect_delay_set(0.05, 0.5)
        self.client.on_connect = lambda c, *_: c.subscribe("swarmctl/swarm/+/drone/+/state")
        self.client.on_message = self._on_message
        self.client.connect_async("127.0.0.1", broker_port, keepalive=5)
        self.client.loop_start()

    def _on_message(self, *_: Any) -> None:
        with self.lock:
            self.times.append(time.monotonic())

    def longest_gap(self, t0: float, t1: float) -> float:
        """The longest wall interval within [t0, t1] with no drone state received (the ends count: a link
        that never came back is a gap to the end of the flight)."""
        with self.lock:
            ts = [t0, *(t for t in self.times if t0 <= t <= t1), t1]
        return max(b - a for a, b in zip(ts, ts[1:], strict=False))

    def close(self) -> None:
        self.client.loop_stop()
        self.client.disconnect()


@dataclass
class Swarm:
    """The swarm ``swarmctl sitl-up --detach`` started; managed through the CLI as a user would."""

    mission: Path
    run_dir: Path
    speedup: float
    binary: Path | None
    n: int
    base_port: int
    instance_base: int
    pids_ever: list[int] = field(default_factory=list)

    def cli(self, *args: str, timeout_s: float = 300.0) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-m", "swarmctl", *args], capture_output=True, text=True,
                              timeout=timeout_s, cwd=REPO)

    def up(self) -> None:
        kind = ["--binary", str(self.binary), "--instance-base", str(self.instance_base)] if self.binary else ["--surrogate"]
        p = self.cli("sitl-up", str(self.mission), *kind, "--detach", "--run-dir", str(self.run_dir),
                     "--speedup", f"{self.speedup:g}", "--base-port", str(self.base_port))
        if p.returncode != 0:
            raise SystemExit(f"soak: sitl-up failed ({p.returncode}): {p.stderr[-2000:]}")
        self.pids_ever += self.pids()

    def down(self) -> None:
        p = self.cli("sitl-down", "--run-dir", str(self.run_dir))
        if p.returncode != 0:
            raise SystemExit(f"soak: sitl-down failed ({p.returncode}): {p.stderr[-2000:]}")

    def pids(self) -> list[int]:
        state = json.loads((self.run_dir / "state.json").read_text())
        return [int(i["pid"]) for i in state["instances"]]

    def pgids(self) -> list[int]:
        state = json.loads((self.run_dir / "state.json").read_text())
        return [int(i["pgid"]) for i in state["instances"]]

    def status(self) -> list[dict[str, Any]]:
        p = self.cli("sitl-status", "--run-dir", str(self.run_dir), "--json", timeout_s=60)
        if p.returncode not in (0, 3):
            raise SystemExit(f"soak: sitl-status failed ({p.returncode}): {p.stderr[-2000:]}")
        return list(json.loads(p.stdout)["instances"])

    def flight_ports(self) -> list[int]:
        return list(range(self.base_port, self.base_port + self.n))

    def status_ports(self) -> list[int]:
        return list(range(self.base_port + 100, self.base_port + 100 + self.n))


def flying(instances: list[dict[str, Any]]) -> list[int]:
    """Drone ids alive and armed (in the air, or able to be)."""
    return [int(i["drone_id"]) for i in instances if i.get("alive") and i.get("armed")]


class LogTail:
    """Reads the flight log's new lines as they are flushed, stamping each with the wall time it was seen."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.offset = 0
        self.buf = ""
        self.lines: list[tuple[float, dict[str, Any]]] = []

    def poll(self) -> None:
        try:
            with self.path.open(encoding="utf-8") as f:
                f.seek(self.offset)
                chunk = f.read()
                self.offset = f.tell()
        except FileNotFoundError:
            return
        now = time.monotonic()
        self.buf += chunk
        *full, self.buf = self.buf.split("\n")
        for ln in full:
            if ln.strip():
                try:
                    self.lines.append((now, json.loads(ln)))
                except json.JSONDecodeError:
                    pass

    def first_event(self, kind: str) -> float | None:
        return next((t for t, o in self.lines if o.get("type") == "event" and o.get("kind") == kind), None)

    def phase_at(self, t: float) -> str | None:
        kinds = [o["kind"] for tt, o in self.lines if o.get("type") == "event" and tt <= t]
        return kinds[-1] if kinds else None

    def first_acting(self, after: float, victim: int | None) -> tuple[float, dict[str, Any]] | None:
        """The first line after ``after`` that acts on the fault: for a vehicle fault, a trip, hold or error
        naming the victim, or a step whose verdict holds or lands for a trip on the victim; for a signal, the
        signal event."""
        name = None if victim is None else f"uav_{victim}"
        for t, o in self.lines:
            if t < after:
                continue
            if o.get("type") == "event" and o.get("kind") in ACTING_EVENTS:
                msg = str(o.get("message", ""))
                if (name is None and o.get("kind") == "signal") or (name is not None and name in msg):
                    return t, o
            if name is not None and o.get("type") == "step":
                verdict = o.get("verdict") or {}
                if verdict.get("action") in ("HOLD", "LAND") and any(
                        victim in (trip.get("drones") or []) for trip in verdict.get("trips") or []):
                    return t, o
        return None


def fly_once(k: int, fault: str, rng: random.Random, args: argparse.Namespace, swarm: Swarm, broker: Broker,
             relay: Relay, clock: StateClock, span_s: float, workdir: Path) -> dict[str, Any]:
    log = workdir / f"flight{k:03d}.jsonl"
    out_path, err_path = workdir / f"flight{k:03d}.out", workdir / f"flight{k:03d}.err"
    argv = [sys.executable, "-m", "swarmctl", "fly", str(args.mission), "--run-dir", str(swarm.run_dir), "--yes",
            "--policy", args.policy, "--hold-s", f"{args.hold_s:g}", "--log", str(log), "--start-tolerance-m", "30",
            "--mqtt", f"mqtt://127.0.0.1:{relay.port}"]
    for stale in (log, out_path, err_path):  # a rerun in the same --work-dir must not read the last run's log
        stale.unlink(missing_ok=True)
    victim = rng.randrange(swarm.n) if fault in VEHICLE_FAULTS else None
    delay_s = rng.uniform(0.0, span_s)
    pgids = swarm.pgids()
    t_start = time.monotonic()
    with out_path.open("w") as fout, err_path.open("w") as ferr:
        proc = subprocess.Popen(argv, stdout=fout, stderr=ferr, text=True, cwd=REPO, start_new_session=True,
                                env={**os.environ, "SWARMCTL_MQTT_URL": ""})
    tail = LogTail(log)
    t_fault: float | None = None
    restart_at: float | None = None
    deadline = t_start + args.flight_timeout_s
    hung = False
    while proc.poll() is None:
        tail.poll()
        now = time.monotonic()
        t_takeoff = tail.first_event("takeoff")
        if t_fault is None and fault != "none" and t_takeoff is not None and now >= t_takeoff + delay_s:
            t_fault = now
            # The whole process group: a real arducopter runs under sitl-up's parent-keeper process.
            if fault == "kill_vehicle":
                os.killpg(pgids[victim], signal.SIGKILL)  # type: ignore[index]
            elif fault == "stop_vehicle":
                os.killpg(pgids[victim], signal.SIGSTOP)  # type: ignore[index]
            elif fault == "broker_restart":
                broker.kill()
                restart_at = now + 1.0
            elif fault == "mqtt_drop":
                relay.drop(2.0)
            elif fault == "sigint":
                os.kill(proc.pid, signal.SIGINT)
        if restart_at is not None and now >= restart_at:
            broker.start()
            restart_at = None
        if now > deadline:
            hung = True
            os.killpg(proc.pid, signal.SIGKILL)
            break
        time.sleep(0.02)
    proc.wait()
    t_end = time.monotonic()
    if restart_at is not None:  # the flight ended inside the broker's 1 s outage
        time.sleep(max(0.0, restart_at - time.monotonic()))
        broker.start()
    if fault == "stop_vehicle" and t_fault is not None:
        os.killpg(pgids[victim], signal.SIGCONT)  # type: ignore[index]
    tail.poll()
    leaked = [p for p in session_members(proc.pid) if p != proc.pid]
    for p in leaked:  # report them, then clean up what is ours
        try:
            os.kill(p, signal.SIGKILL)
        except ProcessLookupError:
            pass
    leaked_ports = [p for p in swarm.flight_ports() if not port_free(p, socket.SOCK_DGRAM)]

    out_lines = out_path.read_text().strip().splitlines()
    summary: dict[str, Any] | None = None
    if out_lines:
        try:
            summary = json.loads(out_lines[-1])
        except json.JSONDecodeError:
            summary = None
    err = err_path.read_text()
    tracebacks = err.count("Traceback (most recent call last)") + err.count("ExceptionGroup")
    log_summary = next((o for _, o in reversed(tail.lines) if o.get("type") == "summary"), None)
    log_complete = log_summary is not None and log_summary.get("exit_code") == proc.returncode

    # Every drone landed, or (the victim of a vehicle fault) reported dead: not landed, and named by a trip.
    landed_or_dead = False
    if summary is not None:
        per = summary.get("landed_per_drone") or []
        trips = " ".join(str(t) for t in summary.get("trips") or [])
        landed_or_dead = len(per) == swarm.n and all(
            ok or (victim == i and t_fault is not None and f"uav_{i}" in trips) for i, ok in enumerate(per))

    # Independent check: ask the swarm itself which drones are alive and armed, after the settle time.
    settle_deadline = time.monotonic() + args.settle_s
    while True:
        instances = swarm.status()
        up = flying(instances)
        if not up or time.monotonic() > settle_deadline:
            break
        time.sleep(1.0)

    acting = tail.first_acting(t_fault, victim) if t_fault is not None else None
    detect_wall_s = None if acting is None or t_fault is None or fault in ("broker_restart", "mqtt_drop") \
        else round(acting[0] - t_fault, 3)
    gap = clock.longest_gap(t_fault - 1.0, t_end) if t_fault is not None and fault in ("broker_restart", "mqtt_drop") \
        else None
    t_takeoff = tail.first_event("takeoff")
    phase = None if t_fault is None else tail.phase_at(t_fault)
    return {
        "benchmark": "soak",
        "flight": k,
        "fault": fault,
        "applied": t_fault is not None,
        "fault_at_s": None if t_fault is None or t_takeoff is None else round(t_fault - t_takeoff, 3),
        "phase": phase,
        "victim": None if victim is None else f"uav_{victim}",
        "outcome": None if summary is None else summary.get("outcome"),
        "exit_code": proc.returncode,
        "expected_exit_codes": expected_exit(fault, t_fault is not None, phase, tail.first_event("formed") is not None),
        "hung": hung,
        "landed_or_dead": landed_or_dead,
        "drones_left_flying": len(up),
        "log_complete": log_complete,
        "tracebacks": tracebacks,
        "leaked_processes": len(leaked),
        "leaked_ports": len(leaked_ports),
        "detect_wall_s": detect_wall_s,
        "detect_vehicle_s": None if detect_wall_s is None else round(detect_wall_s * swarm.speedup, 3),
        "detected_by": None if acting is None else (acting[1].get("message") or (acting[1].get("verdict") or {})
                                                    .get("trips")),
        "telemetry_gap_s": None if gap is None else round(gap, 3),
        "wall_s": round(t_end - t_start, 2),
        "_span": (tail.first_event("takeoff"), tail.first_event("land")),
    }


def battery_refusal(err_path: Path) -> bool:
    """Whether ``fly`` refused at preflight, nothing armed, because of the batteries only."""
    err = err_path.read_text()
    line = next((ln for ln in err.splitlines() if ln.startswith("error: preflight failed")), "")
    return bool(line) and all("battery" in part for part in line.split(":", 2)[-1].split(";"))


def detector(message: str) -> str:
    """Which check acted first, from the flight-log line ``detected_by`` quotes."""
    if any(k in message for k in ("not confirmed landed", "land got no answer", "land failed", "RTL failed",
                                  "RTL got no answer")):
        return "landing check"
    if "while landing" in message:
        return "signal (ignored while landing)"
    if "SIGINT" in message or "SIGTERM" in message:
        return "signal"
    if "telemetry" in message and "during" in message:
        return "telemetry age (phase)"
    if "telemetry" in message:
        return "telemetry age (monitor)"
    if "link lost" in message:
        return "link lost"
    return message.split(":")[0]


def report(path: Path) -> str:
    """A markdown table per fault from a ``--out`` JSONL file (what docs/reliability.md quotes)."""
    rows, summary = [], None
    for ln in path.read_text().splitlines():
        if ln.startswith("{"):
            obj = json.loads(ln)
            if obj.get("summary"):
                summary = obj
            else:
                rows.append(obj)
    out = ["| fault | flights (applied) | exit codes seen | as documented | detected after, vehicle s (mean / max) "
           "| telemetry gap, wall s (max) | by |", "|---|---|---|---|---|---|---|"]
    for f in FAULTS:
        mine = [r for r in rows if r["fault"] == f]
        if not mine:
            continue
        codes = sorted({r["exit_code"] for r in mine})
        # A fault that falls into the landing (by the phase, or because the landing check is what reported it:
        # the phase is read by wall time and lags the log) is not a detection time of the monitor.
        det = [r["detect_vehicle_s"] for r in mine if r["detect_vehicle_s"] is not None and r["phase"] != "land"
               and detector(str(r["detected_by"])) != "landing check"]
        gaps = [r["telemetry_gap_s"] for r in mine if r["telemetry_gap_s"] is not None]
        by = sorted({detector(str(r["detected_by"])) for r in mine
                     if r["detected_by"] and r["fault"] not in ("broker_restart", "mqtt_drop")})
        out.append(f"| `{f}` | {len(mine)} ({sum(r['applied'] for r in mine)}) | {', '.join(map(str, codes))} "
                   f"| {sum(r['exit_code'] in r['expected_exit_codes'] for r in mine)}/{len(mine)} "
                   f"| {f'{sum(det) / len(det):.2f} / {max(det):.2f}' if det else '-'} "
                   f"| {f'{max(gaps):.2f}' if gaps else '-'} | {', '.join(by) or '-'} |")
    if summary is not None:
        totals = ", ".join(f"{k.replace('_', ' ')} {summary[k]}" for k in (
            "drones_left_flying", "not_landed_or_dead", "incomplete_logs", "tracebacks", "hung",
            "leaked_processes", "leaked_ports", "unexpected_exit_codes", "relaunches", "recharges"))
        out.append("")
        out.append(f"{summary['flights']} flights, {summary['version']}, speedup {summary['speedup']:g}, seed "
                   f"{summary['seed']}, {summary['wall_s']:.0f} s wall: {totals}.")
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv[:1] == ["--report"]:
        if len(argv) != 2:
            raise SystemExit("usage: soak.py --report SOAK.jsonl")
        print(report(Path(argv[1])))
        return 0
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mission", nargs="?", type=Path, default=REPO / "missions" / "triangle.yaml")
    ap.add_argument("--flights", type=int, default=50)
    ap.add_argument("--binary", type=Path, default=None, help="real arducopter SITL binary (default: surrogate copters)")
    ap.add_argument("--speedup", type=float, default=8.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--faults", default=",".join(FAULTS), help="comma-separated subset of " + ", ".join(FAULTS))
    ap.add_argument("--schedule", choices=("random", "cycle"), default="random")
    ap.add_argument("--policy", default="greedy")
    ap.add_argument("--hold-s", type=float, default=4.0, help="fly --hold-s (vehicle seconds)")
    ap.add_argument("--settle-s", type=float, default=30.0, help="wall seconds a continued copter has to land itself")
    ap.add_argument("--flight-timeout-s", type=float, default=240.0)
    ap.add_argument("--work-dir", type=Path, default=None, help="default: a fresh directory under runs/soak/")
    ap.add_argument("--out", type=Path, default=None, help="also write the JSON lines here")
    args = ap.parse_args(argv)
    faults = [f.strip() for f in args.faults.split(",") if f.strip()]
    bad = [f for f in faults if f not in FAULTS]
    if bad or not faults:
        ap.error(f"--faults: unknown {bad}; choose from {', '.join(FAULTS)}")
    args.mission = args.mission.resolve()
    workdir = (args.work_dir or REPO / "runs" / "soak" / time.strftime("%Y%m%d-%H%M%S")).resolve()
    workdir.mkdir(parents=True, exist_ok=True)
    rng = random.Random(args.seed)

    mission = load_mission(args.mission)
    n = mission.n_drones
    sink = args.out.open("w") if args.out else None

    def emit(obj: dict[str, Any]) -> None:
        line = json.dumps(obj)
        print(line, flush=True)
        if sink:
            sink.write(line + "\n")
            sink.flush()

    broker = Broker(workdir)
    broker.start()
    relay = Relay(broker.port)
    clock = StateClock(broker.port)
    swarm = Swarm(args.mission, workdir / "sitl", args.speedup, args.binary, n, free_base_port(n),
                  rng.randrange(10, 60))
    version = "surrogate copter (swarmctl)"
    rows: list[dict[str, Any]] = []
    t0 = time.monotonic()
    try:
        swarm.up()
        if args.binary:
            version = json.loads((swarm.run_dir / "state.json").read_text()).get("version") or str(args.binary)
        span_s = 0.0
        for k in range(args.flights):
            # The first flight is clean: it measures the span the faults' times are drawn from.
            if k == 0:
                fault = "none"
            else:
                fault = faults[(k - 1) % len(faults)] if args.schedule == "cycle" else rng.choice(faults)
            row = fly_once(k, fault, rng, args, swarm, broker, relay, clock, span_s, workdir)
            recharged = False
            if row["exit_code"] == 3 and battery_refusal(workdir / f"flight{k:03d}.err"):
                # SITL's simulated batteries run down over many flights, and fly's preflight refuses them (as it
                # should). A real operator swaps batteries: relaunch the swarm and fly this flight again.
                swarm.down()
                swarm.up()
                row = fly_once(k, fault, rng, args, swarm, broker, relay, clock, span_s, workdir)
                recharged = True
            row["recharged"] = recharged
            takeoff, land = row.pop("_span")
            if not row["applied"] or row["fault"] in ("none", "broker_restart", "mqtt_drop"):
                if takeoff is not None and land is not None and row["exit_code"] == 0:
                    span_s = land - takeoff
            relaunch = row["fault"] in VEHICLE_FAULTS and row["applied"]
            if not relaunch:
                st = swarm.status()
                relaunch = not all(i.get("alive") and i.get("ready") for i in st)
            if relaunch:
                swarm.down()
                swarm.up()
            row["relaunched"] = relaunch
            rows.append(row)
            emit(row)
    finally:
        try:
            if (swarm.run_dir / "state.json").exists():
                swarm.down()
        finally:
            clock.close()
            relay.close()
            broker.stop()
        if sink:
            sink.close()
    time.sleep(0.5)
    end_procs = [p for p in [*swarm.pids_ever, *broker.pids] if pid_alive(p)]
    end_ports = [p for p in [*swarm.flight_ports(), *swarm.status_ports()] if not port_free(p, socket.SOCK_DGRAM)]
    if not port_free(broker.port, socket.SOCK_STREAM):
        end_ports.append(broker.port)

    by_fault: dict[str, dict[str, Any]] = {}
    for f in FAULTS:
        mine = [r for r in rows if r["fault"] == f]
        if not mine:
            continue
        det = [r["detect_vehicle_s"] for r in mine if r["detect_vehicle_s"] is not None]
        detw = [r["detect_wall_s"] for r in mine if r["detect_wall_s"] is not None]
        gaps = [r["telemetry_gap_s"] for r in mine if r["telemetry_gap_s"] is not None]
        by_fault[f] = {
            "flights": len(mine),
            "applied": sum(r["applied"] for r in mine),
            "as_expected": sum(r["exit_code"] in r["expected_exit_codes"] for r in mine),
            "detect_vehicle_s_mean": round(sum(det) / len(det), 3) if det else None,
            "detect_vehicle_s_max": max(det) if det else None,
            "detect_wall_s_max": max(detw) if detw else None,
            "telemetry_gap_s_max": max(gaps) if gaps else None,
        }
    summary = {
        "benchmark": "soak",
        "summary": True,
        "flights": len(rows),
        "version": version,
        "speedup": args.speedup,
        "seed": args.seed,
        "unexpected_exit_codes": sum(r["exit_code"] not in r["expected_exit_codes"] for r in rows),
        "not_landed_or_dead": sum(not r["landed_or_dead"] for r in rows),
        "drones_left_flying": sum(r["drones_left_flying"] for r in rows),
        "incomplete_logs": sum(not r["log_complete"] for r in rows),
        "tracebacks": sum(r["tracebacks"] for r in rows),
        "hung": sum(r["hung"] for r in rows),
        "leaked_processes": sum(r["leaked_processes"] for r in rows) + len(end_procs),
        "leaked_ports": sum(r["leaked_ports"] for r in rows) + len(end_ports),
        "relaunches": sum(r["relaunched"] for r in rows),
        "recharges": sum(r["recharged"] for r in rows),
        "by_fault": by_fault,
        "wall_s": round(time.monotonic() - t0, 1),
        "work_dir": str(workdir),
    }
    if sink:
        with args.out.open("a") as f:
            f.write(json.dumps(summary) + "\n")
    print(json.dumps(summary), flush=True)
    ok = all(summary[k] == 0 for k in ("unexpected_exit_codes", "not_landed_or_dead", "drones_left_flying",
                                       "incomplete_logs", "tracebacks", "hung", "leaked_processes", "leaked_ports"))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
