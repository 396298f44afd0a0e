"""Running the web map: live from the broker (``serve_live``), or replaying a flight log (``serve_replay``).

Both serve the same page from one ``WebMonitor`` drawing one ``SwarmView``; they differ only in what feeds the
view. They run until ``duration_s`` has passed (0: until cancelled) and never print: ``on_ready`` gets the
server once it listens (the CLI prints its URL).
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

from swarmctl.errors import MissionError
from swarmctl.telemetry.watch import SwarmView
from swarmctl.telemetry.web.server import MapInfo, WebMonitor

if TYPE_CHECKING:
    from swarmctl.mission.models import Mission
    from swarmctl.telemetry.mqtt import MqttConfig

COMMAND_ACK_WAIT_S = 5.0
"""How long the server waits for the vehicle's acknowledgement of a command the page sent."""


def mission_map_info(mission: Mission | None, name: str | None) -> MapInfo:
    """The page's geometry from a mission (targets, starts, geofence), or just its name."""
    if mission is None:
        return MapInfo(mission=name)
    return MapInfo(mission=mission.name, targets_m=[list(map(float, p)) for p in mission.targets_m],
                   starts_m=[list(map(float, p)) for p in mission.starts_m],
                   geofence_m=mission.geofence.as_array().tolist(),
                   min_separation_m=float(mission.safety.min_separation_m))


async def _start(web: WebMonitor, port: int) -> WebMonitor:
    try:
        return await web.start("127.0.0.1", port)
    except OSError as err:
        raise MissionError(f"--port {port}: cannot listen on 127.0.0.1:{port} ({err.strerror or err})",
                           hint="pick another port, or --port 0 for any free one") from None


async def _run(web: WebMonitor, feed: Any, duration_s: float, on_ready: Callable[[WebMonitor], None] | None) -> None:
    """Serve while ``feed`` feeds the view; after a feed that ends (a replay), keep serving its last frame."""
    loop = asyncio.get_running_loop()
    t0 = loop.time()
    task = asyncio.ensure_future(feed)
    try:
        if on_ready is not None:
            on_ready(web)
        done, _ = await asyncio.wait({task}, timeout=duration_s if duration_s > 0 else None)
        if task in done:
            task.result()  # the feed's error (a refused broker); a replay that ended just returns
            if duration_s > 0:
                await asyncio.sleep(max(0.0, duration_s - (loop.time() - t0)))
            else:
                await asyncio.Event().wait()
    finally:
        task.cancel()
        with contextlib.suppress(asyncio.CancelledError, Exception):
            await task
        await web.close()


async def serve_live(cfg: MqttConfig, mission_name: str | None, info: MapInfo, *, port: int, duration_s: float = 0.0,
                     on_ready: Callable[[WebMonitor], None] | None = None) -> SwarmView:
    """Serve the web map of ``mission_name`` (every mission when None: the page shows the busiest) from the
    broker until ``duration_s`` (0: until cancelled). Commands are forwarded when the mission is known.

    Raises:
        MissionError: the port is taken.
        BrokerError: the first connection to the broker failed.
    """
    from swarmctl.telemetry.commands import send_command
    from swarmctl.telemetry.watch import watch_swarm

    view = SwarmView(cfg.prefix)
    forward = None
    if info.mission is not None:
        name = info.mission

        async def forward_command(payload: bytes) -> dict[str, Any] | None:
            return await send_command(cfg, name, payload, wait_s=COMMAND_ACK_WAIT_S)

        forward = forward_command
    web = WebMonitor(view, info, mode="live", forward=forward, connection=lambda: f"broker {cfg.redacted_url()}")
    await _start(web, port)
    await _run(web, watch_swarm(cfg, mission_name, view=view), duration_s, on_ready)
    return view


async def serve_replay(path: str | Path, *, port: int, duration_s: float = 0.0, speed: float = 1.0,
                       on_ready: Callable[[WebMonitor], None] | None = None) -> SwarmView:
    """Serve the web map replaying the flight log at ``path`` (view-only) until ``duration_s`` (0: Ctrl-C).

    Raises:
        MissionError: not a flight log, or the port is taken.
    """
    from swarmctl.telemetry.web.replay import map_info, read_log_lines, replay

    header, _ = read_log_lines(path)  # fail before listening
    view = SwarmView("swarmctl")
    web = WebMonitor(view, map_info(header), mode="replay", forward=None,
                     connection=lambda: f"replay of {Path(path).name}")
    await _start(web, port)
    await _run(web, replay(path, view, speed=speed), duration_s, on_ready)
    return view
