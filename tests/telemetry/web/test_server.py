"""The web map's server without a browser: the snapshot the page draws, the page served from the package, the
refusals (a foreign Host or Origin, a malformed or foreign command, a view-only monitor), the replay's feed,
and the CLI's user errors."""

from __future__ import annotations

import asyncio
import json
import socket
import time
from pathlib import Path

import pytest
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.telemetry.commands import sign_command
from swarmctl.telemetry.flightlog import FlightLog
from swarmctl.telemetry.watch import SwarmView
from swarmctl.telemetry.web.replay import replay
from swarmctl.telemetry.web.server import MapInfo, WebMonitor, check_command, snapshot, static_file

SECRET = b"server-test-secret-0123456789"


def _drone(i: int, stamp: float) -> str:
    return json.dumps({"stamp_unix_s": stamp, "drone_id": i, "pos_m": [1.0 * i, 2.0, 5.0], "vel_m_s": [1.0, 0.0, 0.0],
                       "mode": "GUIDED", "armed": True, "battery": 90.0, "link_age_s": 0.1})


def test_snapshot_marks_stale_drones_and_withholds_their_armed_state() -> None:
    now = time.time()
    view = SwarmView("swarmctl")
    view.update("swarmctl/swarm/m/drone/0/state", _drone(0, now - 0.1))
    view.update("swarmctl/swarm/m/drone/1/state", _drone(1, now - 3.0))
    view.update("swarmctl/swarm/m/swarm", json.dumps({"stamp_unix_s": now, "phase": "transit", "step": None,
                                                      "flight_id": "F", "formation_error_m": 4.0}))
    snap = snapshot(view, None, now)
    assert snap["mission"] == "m"
    d0, d1 = snap["drones"]
    assert (d0["stale"], d0["armed"]) == (False, True) and (d1["stale"], d1["armed"]) == (True, None)
    assert snap["swarm"]["phase"] == "transit" and snap["swarm"]["flight_id"] == "F"
    assert len(d0["trail"]) == 1 and snap["history"][0][1] == 4.0


def test_the_page_is_package_data_and_fetches_nothing_from_elsewhere() -> None:
    html = static_file("index.html").decode()
    js = static_file("app.js").decode()
    assert 'src="/app.js"' in html and 'href="/style.css"' in html
    for text in (html, js, static_file("style.css").decode()):
        assert "http://" not in text and "https://" not in text and "//cdn" not in text


def test_check_command_takes_only_a_signed_command_for_its_mission() -> None:
    good = json.loads(sign_command("hold", "m", SECRET, now_s=time.time()))
    assert json.loads(check_command(good, "m")) == good
    for bad, why in [({**good, "mission": "other"}, "mission"), ({**good, "kind": "selfdestruct"}, "kind"),
                     ({k: v for k, v in good.items() if k != "hmac"}, "fields"), ({**good, "hmac": "XYZ"}, "hex"),
                     ({**good, "secret": "x"}, "fields")]:
        with pytest.raises(ValueError, match=why):
            check_command(bad, "m")


async def _request(port: int, raw: bytes) -> tuple[int, bytes]:
    reader, writer = await asyncio.open_connection("127.0.0.1", port)
    writer.write(raw)
    await writer.drain()
    data = await reader.read()
    writer.close()
    status = int(data.split(b" ", 2)[1])
    return status, data.split(b"\r\n\r\n", 1)[1]


async def test_the_server_refuses_foreign_hosts_and_origins_and_forwards_good_commands() -> None:
    sent: list[bytes] = []

    async def forward(payload: bytes) -> dict | None:
        sent.append(payload)
        return {"accepted": True, "kind": json.loads(payload)["kind"], "reason": "accepted"}

    web = await WebMonitor(SwarmView("swarmctl"), MapInfo(mission="m"), forward=forward).start(port=0)
    try:
        host = f"127.0.0.1:{web.port}"
        status, body = await _request(web.port, f"GET / HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
        assert status == 200 and b"swarmctl monitor" in body
        status, _ = await _request(web.port, b"GET / HTTP/1.1\r\nHost: attacker.example:80\r\n\r\n")
        assert status == 421  # DNS rebinding: a foreign name resolving to 127.0.0.1
        cmd = sign_command("hold", "m", SECRET, now_s=time.time())

        def post(origin: str, body: bytes = cmd) -> bytes:
            return (f"POST /api/command HTTP/1.1\r\nHost: {host}\r\nOrigin: {origin}\r\n"
                    f"Content-Length: {len(body)}\r\n\r\n").encode() + body

        status, _ = await _request(web.port, post("http://attacker.example"))
        assert status == 403 and not sent
        status, body = await _request(web.port, post(f"http://{host}", b'{"kind": "hold"}'))
        assert status == 400 and not sent
        status, body = await _request(web.port, post(f"http://{host}"))
        assert status == 200 and json.loads(body)["ack"]["accepted"] and json.loads(sent[0]) == json.loads(cmd)
        status, body = await _request(web.port, f"GET /api/config HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())
        assert json.loads(body)["commands"] is True
    finally:
        await web.close()


async def test_a_view_only_monitor_forwards_nothing() -> None:
    web = await WebMonitor(SwarmView("swarmctl"), MapInfo(mission="m"), forward=None, mode="replay").start(port=0)
    try:
        cmd = sign_command("land", "m", SECRET, now_s=time.time())
        raw = (f"POST /api/command HTTP/1.1\r\nHost: 127.0.0.1:{web.port}\r\nContent-Length: {len(cmd)}\r\n\r\n"
               ).encode() + cmd
        status, body = await _request(web.port, raw)
        assert status == 403 and b"view-only" in body
    finally:
        await web.close()


async def test_replay_feeds_the_view_what_fly_published(tmp_path: Path) -> None:
    path = tmp_path / "f.jsonl"
    with FlightLog(path) as log:
        log.header(mission="rep", agent_names=["uav_0", "uav_1"], targets_m=[[0, 0], [5, 0]], flight_id="X")
        log.event(0.0, "takeoff", "up")
        for k in range(5):
            log.step(t_s=0.01 * k, step=k, phase="policy" if k < 3 else "hold", pos_m=[[k, 0], [k, 5]],
                     vel_m_s=[[1, 0], [1, 0]], alt_m=[5, 5], verdict={"action": "FLY", "trips": []},
                     formation_error_m=1.0, min_separation_m=5.0, telemetry_age_s=[0, 0])
        log.event(0.05, "landed", "down")
    view = SwarmView("swarmctl")
    await replay(path, view, speed=10.0)
    m = view.missions["rep"]
    assert m.phase == "landed" and m.step == 5 and sorted(m.drones) == [0, 1]
    assert m.drones[1]["pos_m"] == [4, 5, 5] and len(m.trails[0]) == 5 and len(m.history) >= 5
    assert m.status is not None and m.status["state"] == "offline"


def _run(args: list[str]):
    return CliRunner().invoke(app, args, env={"SWARMCTL_MQTT_URL": "", "COLUMNS": "200"})


def test_cli_user_errors(tmp_path: Path) -> None:
    r = _run(["monitor", "--replay", str(tmp_path / "nope.jsonl"), "--port", "0", "--duration-s", "1"])
    assert r.exit_code == 2 and "no such file" in r.output
    (tmp_path / "bad.jsonl").write_text('{"type": "step"}\n')
    r = _run(["monitor", "--replay", str(tmp_path / "bad.jsonl"), "--port", "0", "--duration-s", "1"])
    assert r.exit_code == 2 and "no header line" in r.output
    r = _run(["monitor", "--web", "--port", "0", "--duration-s", "1"])
    assert r.exit_code == 2 and "no broker given" in r.output
    r = _run(["monitor", "--web", "--plain", "--duration-s", "1", "--mqtt", "mqtt://127.0.0.1:1"])
    assert r.exit_code == 2 and "--plain is the terminal view's" in r.output
    r = _run(["monitor", "--web", "--port", "70000", "--mqtt", "mqtt://127.0.0.1:1"])
    assert r.exit_code == 2 and "--port" in r.output
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        taken = s.getsockname()[1]
        path = tmp_path / "ok.jsonl"
        with FlightLog(path) as log:
            log.header(mission="x")
        r = _run(["monitor", "--replay", str(path), "--port", str(taken), "--duration-s", "1"])
    assert r.exit_code == 2 and f"cannot listen on 127.0.0.1:{taken}" in r.output and "--port 0" in r.output
