"""How many drones the web map draws live at 5 Hz: a synthetic MQTT publisher, the real ``swarmctl monitor --web``
process, and Debian's headless chromium drawing the page.

For each drone count N, a publisher sends N drones' states (circles, 5 Hz per drone) and a swarm status through
an ``MqttSink`` to a broker (a throw-away mosquitto on 127.0.0.1 unless --mqtt is given); the monitor serves
them; the page's own counters (``window.swarmctl.stats()``, a 5 s window) say how many snapshots it received and
drew per second, how long a draw took, and how many position updates per drone per second it drew. A drone
count is "live at 5 Hz" when the page drew at least 95 % of the 5 updates per drone per second.

    python benchmarks/web_map.py                         # N = 10 25 50 100 200
    python benchmarks/web_map.py --screenshot docs/img/monitor_web_50synthetic.png   # the page at 50 drones

Prints one line per N and the largest N drawn live at 5 Hz; docs/monitor.md quotes its output.
"""

from __future__ import annotations

import argparse
import math
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests"))

from swarmctl_testing import browser  # noqa: E402

from swarmctl.telemetry.mqtt import MqttSink, parse_mqtt_url  # noqa: E402

RATE_HZ = 5.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def start_mosquitto(workdir: Path) -> tuple[subprocess.Popen[bytes], int]:
    binary = shutil.which("mosquitto") or "/usr/sbin/mosquitto"
    port = free_port()
    conf = workdir / "mosquitto.conf"
    lines = [f"listener {port} 127.0.0.1", "allow_anonymous true", "persistence false", "max_queued_messages 100000"]
    if os.geteuid() == 0:
        lines.append("user root")
    conf.write_text("\n".join(lines) + "\n")
    proc = subprocess.Popen([binary, "-c", str(conf)], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc, port
        except OSError:
            time.sleep(0.05)
    proc.kill()
    raise SystemExit("mosquitto did not start")


class Publisher(threading.Thread):
    """N drones on circles, each at RATE_HZ, plus a swarm status; one flight id per N (the view starts over)."""

    def __init__(self, sink: MqttSink, n: int) -> None:
        super().__init__(daemon=True)
        self.sink, self.n = sink, n
        self.stop = threading.Event()
        self.sent = 0

    def run(self) -> None:
        period = 1.0 / RATE_HZ
        t0 = time.perf_counter()
        k = 0
        while not self.stop.is_set():
            t = k * period
            for i in range(self.n):
                a = 0.2 * t + 2 * math.pi * i / self.n
                r = 20.0 + 10.0 * (i % 3)
                self.sink.drone_state(i, {"time_s": t, "pos_m": [r * math.cos(a), r * math.sin(a), 10.0],
                                          "vel_m_s": [-0.2 * r * math.sin(a), 0.2 * r * math.cos(a), 0.0],
                                          "mode": "GUIDED", "armed": True, "battery": 90.0, "link_age_s": 0.05})
                self.sent += 1
            self.sink.swarm_status({"time_s": t, "formation_error_m": 1.0 + 0.5 * math.sin(t), "min_separation_m": 3.0,
                                    "verdict": {"action": "FLY", "aborted": False, "trips": []}, "phase": "control",
                                    "step": k, "flight_id": f"bench-{self.n}"})
            k += 1
            delay = t0 + k * period - time.perf_counter()
            if delay > 0:
                time.sleep(delay)


def cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--drones", type=int, nargs="+", default=[10, 25, 50, 100, 200])
    ap.add_argument("--mqtt", help="broker URL (default: a throw-away mosquitto on 127.0.0.1)")
    ap.add_argument("--warmup-s", type=float, default=3.0)
    ap.add_argument("--screenshot", type=Path, help="save the page, at --screenshot-at drones, as this PNG")
    ap.add_argument("--screenshot-at", type=int, default=50)
    args = ap.parse_args()
    why = browser.missing()
    if why:
        raise SystemExit(why)
    work = Path(tempfile.mkdtemp(prefix="swarmctl-webbench-"))
    broker = None
    if args.mqtt:
        url = args.mqtt
    else:
        broker, bport = start_mosquitto(work)
        url = f"mqtt://127.0.0.1:{bport}/swarmctl"
    cfg = parse_mqtt_url(url, env={})
    sink = MqttSink(cfg, "bench", role="fly", rate_hz=2 * RATE_HZ, queue_size=100_000).start()
    port = free_port()
    monitor = subprocess.Popen([sys.executable, "-m", "swarmctl", "monitor", "bench", "--mqtt", url,
                                "--web", "--port", str(port)], cwd=REPO, stderr=subprocess.DEVNULL,
                               env={**os.environ, "SWARMCTL_MQTT_URL": ""})
    page = f"http://127.0.0.1:{port}/"
    driver = None
    try:
        for _ in range(300):
            try:
                urllib.request.urlopen(page + "api/config", timeout=0.5).close()
                break
            except OSError:
                time.sleep(0.1)
        driver = browser.chrome(1600, 1000)
        driver.get(page)
        print(f"chromium {driver.capabilities.get('browserVersion')}, headless; monitor pid {monitor.pid}; "
              f"{os.cpu_count()} CPUs; drone states at {RATE_HZ:g} Hz each")
        print(f"{'drones':>6} {'msgs/s in':>9} {'snapshots/s':>11} {'draws/s':>7} {'draw ms':>7} {'p95 ms':>6} "
              f"{'updates/drone/s':>15} {'monitor CPU %':>13}  live at 5 Hz")
        live = []
        for n in args.drones:
            pub = Publisher(sink, n)
            pub.start()
            time.sleep(args.warmup_s + 5.0)  # the page's counters cover the last 5 s
            c0, s0, t0 = cpu_s(monitor.pid), pub.sent, time.monotonic()
            time.sleep(5.0)
            c1, s1, t1 = cpu_s(monitor.pid), pub.sent, time.monotonic()
            st = driver.execute_script("return window.swarmctl.stats()")
            ok = st["drones"] == n and st["updates_per_drone_per_s"] >= 0.95 * RATE_HZ
            if ok:
                live.append(n)
            print(f"{n:>6} {(s1 - s0) / (t1 - t0):>9.0f} {st['snapshots_per_s']:>11.1f} {st['draws_per_s']:>7.1f} "
                  f"{st['draw_ms_mean'] or 0:>7.2f} {st['draw_ms_p95'] or 0:>6.2f} "
                  f"{st['updates_per_drone_per_s']:>15.2f} {100 * (c1 - c0) / (t1 - t0):>13.0f}  "
                  f"{'yes' if ok else 'NO'} ({st['drones']} drawn)")
            if args.screenshot and n == args.screenshot_at:
                args.screenshot.parent.mkdir(parents=True, exist_ok=True)
                driver.save_screenshot(str(args.screenshot))
                print(f"screenshot at {n} drones: {args.screenshot}")
            pub.stop.set()
            pub.join(5)
        print(f"largest drone count drawn live at {RATE_HZ:g} Hz: {max(live) if live else 'none'}")
    finally:
        if driver is not None:
            driver.quit()
        monitor.terminate()
        monitor.wait(10)
        sink.close()
        if broker is not None:
            broker.terminate()
            broker.wait(5)


if __name__ == "__main__":
    main()
