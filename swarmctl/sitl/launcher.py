"""Launch a swarm of ArduCopter SITL instances (or surrogate copters) from one mission, and the state file.

- ``build_argv`` / ``surrogate_argv`` are pure: the command line of instance i.
- ``plan_fleet`` decides every instance's directory, ports, home and sysid; ``write_param_files`` writes
  the per-instance parameter file; ``check_ports`` refuses ports in use before anything starts
  (``swarmctl.sitl.ports``: bind probes, and other vehicles already sending to a link).
- ``SitlFleet`` is the async context manager that starts the processes (each in its own session and
  process group), waits until every instance is ready, writes the state file, and tears everything down on
  exit unless ``detach()`` was called.
- ``read_state`` (``swarmctl.sitl.state``) / ``stop_fleet`` serve ``sitl-status`` and ``sitl-down`` in later
  processes; nothing is signalled before ``swarmctl.sitl.processes.check_instance`` has shown it is the
  process ``sitl-up`` started.

Links (docs/sitl.md): instance i sends MAVLink to ``udpclient:127.0.0.1:<flight port>`` on SERIAL0 (flight
clients: ``udpin://127.0.0.1:<flight port>``) and to ``udpclient:127.0.0.1:<status port>`` on SERIAL1
(swarmctl's readiness watch and ``sitl-status``); ``--gcs`` adds SERIAL2. Client-mode links never block the
boot and never listen on all interfaces.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import random
import subprocess
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, NotRequired, TypedDict, Unpack
from urllib.parse import urlparse

from swarmctl.errors import MissionError, VehicleError
from swarmctl.sim.dynamics import DynamicsParams
from swarmctl.sitl import current
from swarmctl.sitl.params import instance_params, write_param_file
from swarmctl.sitl.ports import PortUse, port_problems
from swarmctl.sitl.processes import (
    PARENT_KEEPER,
    TERM_GRACE_S,
    InstanceCheck,
    StopResult,
    check_fleet,
    check_instance,
    group_alive,
    pid_alive,
    proc_start_ticks,
    stop_instances,
)
from swarmctl.sitl.state import (
    STATE_NAME,
    STATE_SCHEMA,
    FleetState,
    InstanceState,
    check_run_dir,
    read_state,
    remove_state,
    state_path,
    write_state,
)

if TYPE_CHECKING:
    from swarmctl.mission import Mission
    from swarmctl.sitl.binaries import ResolvedBinary
    from swarmctl.sitl.probe import StatusLink

# Re-exported: the state file (swarmctl.sitl.state) and process checks (swarmctl.sitl.processes) lived here first,
# and sitl-status/sitl-down/fly and the tests reach them through the launcher.
__all__ = [
    "PARENT_KEEPER", "STATE_NAME", "STATE_SCHEMA", "TERM_GRACE_S", "FleetState", "InstanceCheck", "InstanceState",
    "SitlFleet", "StopResult", "build_argv", "check_fleet", "check_instance", "check_ports", "check_run_dir",
    "group_alive", "pid_alive", "plan_fleet", "proc_start_ticks", "query_fleet", "read_state", "remove_state",
    "state_path", "stop_fleet", "stop_instances", "surrogate_argv", "write_state",
]

DEFAULT_FLIGHT_BASE_PORT = 14540
STATUS_PORT_OFFSET = 100  # status port of drone i = flight base + 100 + i
DEFAULT_SPEEDUP = 1.0
DEFAULT_TIMEOUT_S = 120.0
DEFAULT_SURROGATE_BOOT_DELAY_S = 20.0
AUTO_PORT_TRIES = 20
"""``SitlFleet(flight_base_port=None)``: random port bases tried before giving up."""
AUTO_PORT_RANGE = (20000, 32000)
"""Where ``SitlFleet(flight_base_port=None)`` draws its base (flight ports base+i, status ports base+100+i): below
Linux's default ephemeral range (``ip_local_port_range`` 32768-60999), so no socket's automatic source port can
take a flight port between the check that it is free and the link that binds it (a CI run hit that once)."""
# Shipped inside the package (so a non-editable install has it); the repo's sitl/swarm.parm links to it.
SWARM_PARM = Path(__file__).resolve().parents[1] / "data" / "swarm.parm"

COPTER_GUIDED = 4
# What a stock `arducopter -I n` opens itself (ArduPilot's SITL: RC input, and SERIAL0's default TCP listener).
SITL_RC_IN_PORT = 5501
SITL_MAVLINK_TCP_PORT = 5760
COPTER_STABILIZE = 0


def swarm_parm_path() -> Path:
    """swarmctl's swarm parameter file, ``swarmctl/data/swarm.parm`` (``sitl/swarm.parm`` in the repo)."""
    if not SWARM_PARM.is_file():
        raise VehicleError(f"swarmctl's parameter file {SWARM_PARM} is missing", hint="reinstall swarmctl")
    return SWARM_PARM


def default_run_dir(env: Mapping[str, str] | None = None) -> Path:
    """``$SWARMCTL_STATE_DIR/sitl`` if set, else ``$XDG_STATE_HOME/swarmctl/sitl``, default
    ``~/.local/state/swarmctl/sitl`` (``swarmctl.sitl.current.default_run_dir``)."""
    return current.default_run_dir(env)


# ---------------------------------------------------------------------------------------------- planning
def home_of(mission: Mission, drone_id: int, yaw_deg: float = 0.0) -> tuple[float, float, float, float]:
    """Drone ``drone_id``'s SITL home: the mission origin offset by its ``start_m`` (ENU -> WGS-84).

    Returns (lat_deg, lon_deg, alt_m, yaw_deg), rounded to 1e-7 deg / 1 mm (SITL's --home precision).
    """
    import pymap3d

    o = mission.origin
    x, y = (float(v) for v in mission.starts_m[drone_id])
    lat, lon, alt = pymap3d.enu2geodetic(x, y, 0.0, o.lat_deg, o.lon_deg, o.alt_m)
    return round(float(lat), 7), round(float(lon), 7), round(float(alt), 3), float(yaw_deg)


def mission_frame_xy(
    origin: tuple[float, float, float], lat_deg: float, lon_deg: float, alt_m: float
) -> tuple[float, float]:
    """A geodetic position in the mission frame (x east, y north, metres about ``origin`` = (lat, lon, alt))."""
    import pymap3d

    e, n, _ = pymap3d.geodetic2enu(lat_deg, lon_deg, alt_m, *origin)
    return float(e), float(n)


def mission_origin(mission: Mission) -> tuple[float, float, float]:
    """The mission frame's geodetic origin as (lat_deg, lon_deg, alt_m)."""
    o = mission.origin
    return float(o.lat_deg), float(o.lon_deg), float(o.alt_m)


def gcs_serial_spec(url: str) -> str:
    """``udp://127.0.0.1:14550`` (or ``udpout://``, ``udpclient:``) -> ``udpclient:127.0.0.1:14550``.

    Raises:
        MissionError: not a UDP URL with a host and port (exit 2).
    """
    if url.startswith("udpclient:"):
        rest = url[len("udpclient:"):]
        host, _, port = rest.partition(":")
    else:
        u = urlparse(url)
        if u.scheme not in ("udp", "udpout") or not u.hostname or not u.port:
            raise MissionError(
                f"--gcs {url!r} is not a UDP address", hint="use udp://127.0.0.1:14550 (QGroundControl's default)"
            )
        host, port = u.hostname, str(u.port)
    if not port.isdigit():
        raise MissionError(f"--gcs {url!r} has no port", hint="use udp://127.0.0.1:14550")
    return f"udpclient:{host}:{int(port)}"


class ArgvOptions(TypedDict):
    """``build_argv``'s keywords (what ``surrogate_argv`` passes on)."""

    instance: int
    home: tuple[float, float, float, float]
    sysid: int
    speedup: float
    defaults: Sequence[str | Path]
    flight_port: int
    status_port: int
    gcs_spec: NotRequired[str | None]
    model: NotRequired[str]


def build_argv(
    binary: str | Path,
    *,
    instance: int,
    home: tuple[float, float, float, float],
    sysid: int,
    speedup: float,
    defaults: Sequence[str | Path],
    flight_port: int,
    status_port: int,
    gcs_spec: str | None = None,
    model: str = "quad",
) -> list[str]:
    """The command line of one real ``arducopter`` SITL instance (ArduPilot 4.5+ flags).

    ``--serial0``/``--serial1`` are UDP client links to 127.0.0.1 (no TCP listener that blocks the boot, nothing
    on all interfaces); ``gcs_spec`` sets ``--serial2``, and without it SERIAL2 is ``none`` (a stock binary
    otherwise listens on TCP 5763 + 10*I on all interfaces; seen on ArduCopter 4.7.0-dev). ``-w`` wipes the
    instance's eeprom.bin so the defaults files are what counts. ``--sysid`` and the per-instance file both set
    the sysid (SYSID_THISMAV / MAV_SYSID).
    """
    lat, lon, alt, yaw = home
    argv = [
        str(binary),
        "-I", str(instance),
        "--model", model,
        "--speedup", f"{speedup:g}",
        "--home", f"{lat:.7f},{lon:.7f},{alt:.3f},{yaw:g}",
        "--sysid", str(sysid),
        "--defaults", ",".join(str(p) for p in defaults),
        "--serial0", f"udpclient:127.0.0.1:{flight_port}",
        "--serial1", f"udpclient:127.0.0.1:{status_port}",
    ]
    argv += ["--serial2", gcs_spec if gcs_spec is not None else "none"]
    argv.append("-w")
    return argv


def surrogate_argv(
    python: str | Path,
    *,
    dynamics: DynamicsParams,
    boot_delay_s: float,
    **kwargs: Unpack[ArgvOptions],
) -> list[str]:
    """The surrogate copter's command line: ``build_argv``'s flags after ``python -m swarmctl.sitl.surrogate_copter``,
    then ``--boot-delay-s`` and the mission's ``--dynamics`` (passed as numbers: loading the mission in every
    copter would cost a second of start-up each)."""
    argv = [str(python), "-m", "swarmctl.sitl.surrogate_copter", *build_argv("x", **kwargs)[1:]]
    d = dynamics
    argv += ["--boot-delay-s", f"{boot_delay_s:g}", "--dynamics",
             f"{d.max_speed_m_s:g},{d.max_accel_m_s2:g},{d.time_constant_s:g},{d.substeps},{d.control_period_s:g},"
             f"{d.model},{d.delay_s:g}"]
    return argv


@dataclass(frozen=True)
class InstancePlan:
    """Everything decided about instance ``drone_id`` before it starts."""

    drone_id: int
    sysid: int
    instance: int
    home: tuple[float, float, float, float]
    workdir: Path
    log_path: Path
    parm_path: Path
    flight_port: int
    status_port: int
    argv: tuple[str, ...]

    @property
    def label(self) -> str:
        return f"uav_{self.drone_id}"

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://127.0.0.1:{self.flight_port}"

    @property
    def pymavlink_url(self) -> str:
        return f"udpin:127.0.0.1:{self.flight_port}"


def plan_fleet(
    mission: Mission,
    run_dir: Path,
    *,
    binary: Path | None,
    copter_defaults: Path | None = None,
    speedup: float = DEFAULT_SPEEDUP,
    flight_base_port: int = DEFAULT_FLIGHT_BASE_PORT,
    status_base_port: int | None = None,
    instance_base: int = 0,
    gcs: str | None = None,
    boot_delay_s: float = DEFAULT_SURROGATE_BOOT_DELAY_S,
    python: str = sys.executable,
) -> list[InstancePlan]:
    """Plan every instance (pure: writes nothing). ``binary=None`` plans surrogate copters.

    Drone i: workdir ``run_dir/uav_i``, ``-I instance_base + i``, sysid i + 1, flight port
    ``flight_base_port + i``, status port ``status_base_port + i`` (default ``flight_base_port + 100``).
    Defaults files: ``copter_defaults`` (ArduPilot's copter.parm, real binaries), ``sitl/swarm.parm``, then
    ``uav_i/swarmctl.parm``.
    """
    if not speedup > 0:
        raise MissionError(f"--speedup must be positive, got {speedup:g}")
    status_base = flight_base_port + STATUS_PORT_OFFSET if status_base_port is None else status_base_port
    n = mission.n_drones
    flight, status = range(flight_base_port, flight_base_port + n), range(status_base, status_base + n)
    if min(flight.start, status.start) < 1 or max(flight[-1], status[-1]) > 65535 or set(flight) & set(status):
        raise MissionError(
            f"--base-port {flight_base_port} gives ports outside 1-65535 or overlapping links for {n} drones "
            f"(flight links {flight.start}-{flight[-1]}, status links {status.start}-{status[-1]})",
            hint="pick a base port between 1024 and 65000 (default 14540)",
        )
    if binary is not None and (instance_base < 0 or SITL_MAVLINK_TCP_PORT + 10 * (instance_base + n - 1) > 65535):
        raise MissionError(f"--instance-base {instance_base} is outside 0-{(65535 - SITL_MAVLINK_TCP_PORT) // 10 - n + 1}",
                           hint="arducopter -I n uses ports 5501 + 10n and 5760 + 10n")
    if instance_base < 0:
        raise MissionError(f"--instance-base {instance_base} is negative", hint="use 0 or more")
    gcs_spec = gcs_serial_spec(gcs) if gcs else None
    run_dir = Path(run_dir).absolute()
    plans: list[InstancePlan] = []
    for i in range(mission.n_drones):
        workdir = run_dir / f"uav_{i}"
        parm = workdir / "swarmctl.parm"
        defaults = [*([copter_defaults] if copter_defaults and binary is not None else []), swarm_parm_path(), parm]
        home = home_of(mission, i)
        common = ArgvOptions(
            instance=instance_base + i, home=home, sysid=i + 1, speedup=speedup, defaults=defaults,
            flight_port=flight_base_port + i, status_port=status_base + i, gcs_spec=gcs_spec,
        )
        if binary is None:
            argv = surrogate_argv(python, dynamics=DynamicsParams.from_mission(mission), boot_delay_s=boot_delay_s,
                                  **common)
        else:
            argv = build_argv(binary, **common)
        plans.append(InstancePlan(
            drone_id=i, sysid=i + 1, instance=instance_base + i, home=home, workdir=workdir,
            log_path=workdir / "sitl.log", parm_path=parm, flight_port=flight_base_port + i,
            status_port=status_base + i, argv=tuple(argv),
        ))
    return plans


def write_param_files(mission: Mission, plans: Sequence[InstancePlan], speedup: float) -> None:
    """Create each workdir and write its ``swarmctl.parm`` (sysid, fence radius, scaled timeouts)."""
    for p in plans:
        p.workdir.mkdir(parents=True, exist_ok=True)
        write_param_file(
            p.parm_path,
            instance_params(mission, p.drone_id, speedup),
            header=f"swarmctl: {p.label} (sysid {p.sysid}) of mission {mission.name!r}, speedup {speedup:g}.\n"
            "Written by sitl-up; both ArduPilot parameter-name families (< 4.7 and 4.7+).",
        )


def ports_needed(plans: Sequence[InstancePlan], *, real_binary: bool) -> list[PortUse]:
    """Every port the planned swarm uses on this machine.

    Each drone's flight and status links (UDP 127.0.0.1, which its instance sends to: ``client_link``). For a
    real binary, what a stock ``arducopter -I n`` still opens itself (docs/sitl.md, "Ports and directories"):
    its RC input, UDP 5501 + 10n on all interfaces; and TCP 5760 + 10n on all interfaces, SERIAL0's default
    listener, which ``build_argv`` replaces, but which a listener there shows is another SITL with that ``-I``.
    SERIAL1/SERIAL2 are replaced or ``none``, the built-in ``quad`` model opens no physics ports, and ``--gcs``
    is a destination that many vehicles may share, so none of those is checked.
    """
    uses: list[PortUse] = []
    for p in plans:
        uses.append(PortUse(p.label, "udp", "127.0.0.1", p.flight_port, "flight link", client_link=True))
        uses.append(PortUse(p.label, "udp", "127.0.0.1", p.status_port, "status link", client_link=True))
        if real_binary:
            n = p.instance
            uses.append(PortUse(f"{p.label} (-I {n})", "udp", "0.0.0.0", SITL_RC_IN_PORT + 10 * n,
                                f"arducopter -I {n} RC input"))
            uses.append(PortUse(f"{p.label} (-I {n})", "tcp", "0.0.0.0", SITL_MAVLINK_TCP_PORT + 10 * n,
                                f"arducopter -I {n} SERIAL0 default, TCP MAVLink"))
    return uses


def check_ports(plans: Sequence[InstancePlan], *, real_binary: bool) -> None:
    """Refuse, before anything starts, every port in ``ports_needed`` that is taken: bound by another socket
    (a real bind probe), or a flight/status port another process's vehicle already sends to
    (``swarmctl.sitl.ports``).

    Raises:
        VehicleError: one message listing every drone, port and (when readable) owner (exit 3).
    """
    problems = port_problems(ports_needed(plans, real_binary=real_binary))
    if problems:
        raise VehicleError(
            "ports in use, nothing was started:\n  " + "\n  ".join(problems),
            hint="stop the other swarm (`swarmctl sitl-down --run-dir DIR`), or pick other ports with --base-port "
            "(flight links BASE+i, status links BASE+100+i), and --instance-base for a second real-SITL swarm "
            "(its own ports move by 10 per -I)",
        )


# ---------------------------------------------------------------------------------------------- sitl-down
def stop_fleet(run_dir: Path, grace_s: float = TERM_GRACE_S) -> tuple[FleetState, StopResult]:
    """``sitl-down``: check every recorded instance, stop the verified ones, then remove the state file.

    Instances that fail the check (``swarmctl.sitl.processes.check_instance``) are never signalled. If any did,
    or a verified one survived SIGKILL, the ones that verified are still stopped, the state file is kept (marked
    ``stopping``), and the error lists what happened to each instance.

    Raises:
        MissionError: ``run_dir`` is not a directory (exit 2).
        VehicleError: no or an unreadable state file; or an instance that was not stopped (exit 3).
    """
    state = read_state(run_dir)
    checks = check_fleet(state)
    if any(c.verdict == "ours" for c in checks):
        state = replace(state, stopping=True)  # a foreground sitl-up watching this swarm then ends quietly
        write_state(run_dir, state)
    result = stop_instances(state.instances, surrogate=state.surrogate, binary=state.binary, grace_s=grace_s)
    if not result.complete:
        left = len(result.refused) + len(result.survived)
        raise VehicleError(
            f"sitl-down stopped {len(result.stopped)} of the {len(state.instances)} instances in {run_dir} and left "
            f"{left} alone:\n  " + "\n  ".join(result.notes),
            hint=f"the state file {state_path(run_dir)} was kept. sitl-down only signals the processes sitl-up "
            "started (same pid, start time, process group and command line); check the others with "
            "`ps -o pid,pgid,lstart,args -p PID`, stop them by hand if they are yours, then remove the state file",
        )
    remove_state(run_dir)
    return state, result


def tail_lines(path: Path, n: int = 12) -> list[str]:
    """The last ``n`` lines of a log file (empty if unreadable)."""
    try:
        data = Path(path).read_bytes()[-16384:]
    except OSError:
        return []
    return data.decode(errors="replace").splitlines()[-n:]


# ---------------------------------------------------------------------------------------------- the fleet
@dataclass
class InstanceStatus:
    """What the launcher knows about one instance while it boots (rendered by the CLI's live table)."""

    drone_id: int
    sysid: int
    pid: int | None = None
    stage: str = "starting"
    ready: bool = False
    exit_code: int | None = None
    last_text: str | None = None
    mode: str | None = None
    pos_m: tuple[float, float] | None = None


ProgressFn = Callable[[list[InstanceStatus]], None]


class SitlFleet:
    """Start a swarm, wait for readiness, and tear it down on exit (unless ``detach()`` was called).

    Usage::

        async with SitlFleet(mission, run_dir=tmp, surrogate=True, speedup=10) as fleet:
            fleet.state.instances[0].mavsdk_url  # 'udpin://127.0.0.1:14540'

    ``close()`` is idempotent; leaving the block (also by an exception or cancellation) closes.

    ``flight_base_port=None`` picks free ports: a random base in ``AUTO_PORT_RANGE`` whose flight and status ports are
    all free, tried up to ``AUTO_PORT_TRIES`` times (tests, and several swarms on one machine).
    """

    def __init__(
        self,
        mission: Mission,
        *,
        run_dir: Path,
        surrogate: bool = False,
        binary: Path | None = None,
        mission_path: Path | None = None,
        speedup: float = DEFAULT_SPEEDUP,
        gcs: str | None = None,
        flight_base_port: int | None = DEFAULT_FLIGHT_BASE_PORT,
        status_base_port: int | None = None,
        instance_base: int = 0,
        timeout_s: float = DEFAULT_TIMEOUT_S,
        boot_delay_s: float = DEFAULT_SURROGATE_BOOT_DELAY_S,
        on_progress: ProgressFn | None = None,
        resolve: Callable[[Path | None], ResolvedBinary] | None = None,
    ) -> None:
        self.mission = mission
        self.run_dir = Path(run_dir).absolute()
        self.surrogate = surrogate
        self.binary = binary
        self.mission_path = Path(mission_path).absolute() if mission_path else None
        self.speedup = speedup
        self.gcs = gcs
        self.flight_base_port = flight_base_port
        self.status_base_port = status_base_port
        self.instance_base = instance_base
        self.timeout_s = timeout_s
        self.boot_delay_s = boot_delay_s
        self.on_progress = on_progress
        self._resolve = resolve
        self.plans: list[InstancePlan] = []
        self.procs: list[subprocess.Popen] = []
        self.launched: list[InstanceState] = []
        """What was started, recorded right after each start (the state file's instances once all are up)."""
        self.status: list[InstanceStatus] = []
        self.state: FleetState | None = None
        self._links: list[StatusLink] = []
        self.stop_result: StopResult | None = None
        """What ``close()`` did (None before)."""
        self._detached = False
        self._closed = False
        self._binary_text = sys.executable

    # -------------------------------------------------------------- lifecycle
    async def __aenter__(self) -> SitlFleet:
        try:
            await self.start()
        except BaseException:
            await self.close()
            raise
        return self

    async def __aexit__(self, *exc: object) -> None:
        if self._detached:
            self._release_links()
        else:
            await self.close()

    def detach(self) -> None:
        """Leave the instances running when the context exits; the state file stays for sitl-status/down."""
        self._detached = True
        if self.state is not None:
            self.state = replace(self.state, detached=True)
            write_state(self.run_dir, self.state)

    async def start(self) -> FleetState:
        """Plan, check ports, write parameter files, start every instance, wait until all are ready.

        Raises:
            MissionError: the run directory is not a directory, or bad ports/flags (exit 2).
            VehicleError: a swarm from the run directory still runs, a port is taken, an instance could not start,
                exited or was not ready in time; everything started is stopped again (exit 3).
        """
        if state_path(self.run_dir).exists():
            old = read_state(self.run_dir)
            running = [c for c in check_fleet(old) if c.verdict == "ours"]
            if running:
                raise VehicleError(
                    f"a swarm from {self.run_dir} is still running ({len(running)} of its {len(old.instances)} "
                    "instances)",
                    hint=f"stop it with `swarmctl sitl-down --run-dir {self.run_dir}`, or start this one in another "
                    "--run-dir",
                )
            remove_state(self.run_dir)
        binary_path, version, copter_defaults = None, "surrogate copter (swarmctl)", None
        if not self.surrogate:
            resolve = self._resolve
            if resolve is None:
                from swarmctl.sitl.binaries import resolve_binary

                resolve = resolve_binary
            resolved = resolve(self.binary)
            binary_path, version, copter_defaults = resolved.path, resolved.describe(), resolved.defaults_parm_path
            if copter_defaults is None:
                # The binary embeds no defaults and -w wipes its eeprom: without copter.parm it never arms.
                raise VehicleError(
                    f"no copter.parm for {binary_path}: ArduCopter SITL does not pass its pre-arm checks without "
                    "ArduPilot's copter defaults",
                    hint="put ArduPilot's Tools/autotest/default_params/copter.parm beside the binary, or use the "
                    "downloaded binary (`swarmctl sitl-fetch`), which comes with it; see docs/sitl-binaries.md",
                )
        self._binary_text = str(binary_path or sys.executable)
        auto_ports = self.flight_base_port is None
        pick = random.SystemRandom()
        for attempt in range(AUTO_PORT_TRIES if auto_ports else 1):
            if auto_ports:
                self.flight_base_port, self.status_base_port = pick.randrange(*AUTO_PORT_RANGE, 10), None
            assert self.flight_base_port is not None  # picked just above when it was None
            self.plans = plan_fleet(
                self.mission, self.run_dir, binary=binary_path, copter_defaults=copter_defaults,
                speedup=self.speedup, flight_base_port=self.flight_base_port, status_base_port=self.status_base_port,
                instance_base=self.instance_base, gcs=self.gcs, boot_delay_s=self.boot_delay_s,
            )
            try:
                check_ports(self.plans, real_binary=not self.surrogate)
                break
            except VehicleError:
                if not auto_ports or attempt == AUTO_PORT_TRIES - 1:
                    raise
        try:
            write_param_files(self.mission, self.plans, self.speedup)
        except OSError as err:
            raise MissionError(f"cannot write the run directory {self.run_dir}: {err.strerror} ({err.filename})",
                               hint="pass --run-dir a directory you can write to") from None
        self.status = [InstanceStatus(p.drone_id, p.sysid) for p in self.plans]
        # Bind the status ports before the instances start, so no early message is lost.
        from swarmctl.sitl.probe import StatusLink

        for p in self.plans:
            self._links.append(await StatusLink.open(p.status_port, p.label))
        for p, st in zip(self.plans, self.status, strict=True):
            p.workdir.mkdir(parents=True, exist_ok=True)
            with open(p.log_path, "ab") as log:
                try:
                    cmd = list(p.argv) if self.surrogate else [*PARENT_KEEPER, *p.argv]
                    proc = subprocess.Popen(
                        cmd, cwd=p.workdir, stdin=subprocess.DEVNULL, stdout=log, stderr=subprocess.STDOUT,
                        start_new_session=True,
                    )
                except OSError as err:
                    raise VehicleError(
                        f"{p.label}: cannot start {p.argv[0]}: {err.strerror}",
                        hint="is it an arducopter SITL binary for this machine? (see docs/sitl-binaries.md)",
                    ) from None
            self.procs.append(proc)
            # Recorded at once: the child is not reaped yet, so its pid (and /proc entry) cannot belong to another.
            self.launched.append(InstanceState(
                drone_id=p.drone_id, sysid=p.sysid, pid=proc.pid, pgid=proc.pid,
                pid_start_ticks=proc_start_ticks(proc.pid), instance=p.instance, workdir=str(p.workdir),
                log_path=str(p.log_path), flight_port=p.flight_port, status_port=p.status_port,
                mavsdk_url=p.mavsdk_url, pymavlink_url=p.pymavlink_url,
                status_url=f"udpin:127.0.0.1:{p.status_port}", home=(p.home[0], p.home[1], p.home[2]),
                argv=p.argv,
            ))
            st.pid = proc.pid
        self.state = FleetState(
            run_dir=str(self.run_dir), binary=self._binary_text, version=version,
            speedup=self.speedup, surrogate=self.surrogate,
            mission_path=str(self.mission_path) if self.mission_path else None, mission_name=self.mission.name,
            origin=mission_origin(self.mission), detached=False, owner_pid=os.getpid(), created_unix=time.time(),
            instances=tuple(self.launched),
        )
        write_state(self.run_dir, self.state)
        await self.wait_ready()
        return self.state

    def _release_links(self) -> None:
        for link in self._links:
            link.close()
        self._links = []

    async def close(self) -> None:
        """Stop every instance this fleet started (SIGTERM, then SIGKILL), remove the state file. Idempotent.

        Like ``sitl-down`` it signals only what ``check_instance`` verifies against the records made at start.
        """
        if self._closed:
            return
        self._closed = True
        self._release_links()
        self.stop_result = await asyncio.to_thread(
            stop_instances, self.launched, surrogate=self.surrogate, binary=self._binary_text,
        )
        for proc in self.procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=2.0)
        if self.state is not None and self.stop_result.complete:
            remove_state(self.run_dir)

    # -------------------------------------------------------------- readiness and watching
    def crashed(self) -> list[tuple[InstancePlan, int]]:
        """Instances whose process has exited, with the exit code (negative: killed by that signal)."""
        out = []
        for p, proc, st in zip(self.plans, self.procs, self.status, strict=True):
            rc = proc.poll()
            if rc is not None:
                if not self.surrogate and rc > 128:  # the parent-keeping shell reports a signal as 128 + N
                    rc = 128 - rc
                st.exit_code = rc
                st.stage = f"exited ({rc})"
                out.append((p, rc))
        return out

    def crash_error(self, crashed: list[tuple[InstancePlan, int]], when: str) -> VehicleError:
        parts = []
        for p, rc in crashed:
            how = f"was killed by signal {-rc}" if rc < 0 else f"exited with code {rc}"
            lines = "\n    ".join(tail_lines(p.log_path)) or "(empty log)"
            parts.append(f"{p.label} (sysid {p.sysid}, pid {self.procs[p.drone_id].pid}) {how} {when}; "
                         f"last lines of {p.log_path}:\n    {lines}")
        return VehicleError("\n".join(parts), hint="the other instances were stopped; the logs stay in the run dir")

    def _report(self) -> None:
        for st, link in zip(self.status, self._links, strict=False):
            snap = link.snapshot
            if st.exit_code is None and not st.ready:
                st.stage = snap.stage()
            st.last_text = snap.last_text
            st.mode = snap.mode
            if snap.lat_deg is not None and snap.lon_deg is not None and snap.alt_m is not None:  # set together
                st.pos_m = mission_frame_xy(mission_origin(self.mission), snap.lat_deg, snap.lon_deg, snap.alt_m)
        if self.on_progress is not None:
            self.on_progress(self.status)

    async def wait_ready(self) -> None:
        """Until every instance has a heartbeat, the pre-arm bit, a 3D fix, the EKF's position, and accepts GUIDED.

        Raises:
            VehicleError: an instance exited (drone, exit code, last log lines), or the timeout passed (names
                each drone that was not ready and the last thing it reported).
        """
        from pymavlink.dialects.v20 import ardupilotmega as mav

        deadline = time.monotonic() + self.timeout_s
        next_guided_try = [0.0] * len(self.plans)
        while True:
            crashed = self.crashed()
            if crashed:
                self._report()
                raise self.crash_error(crashed, "while starting")
            for i, (st, link) in enumerate(zip(self.status, self._links, strict=True)):
                if st.ready or not link.snapshot.ready_without_guided or time.monotonic() < next_guided_try[i]:
                    continue
                st.stage = "position ok, trying GUIDED"
                next_guided_try[i] = time.monotonic() + 2.0
                result = await link.set_mode(COPTER_GUIDED)
                if result == mav.MAV_RESULT_ACCEPTED:
                    # Back to the boot mode, so the first client finds the vehicle as ArduCopter leaves it.
                    await link.set_mode(COPTER_STABILIZE)
                    st.ready = True
                    st.stage = "ready"
                else:
                    st.stage = "GUIDED refused" + (f": {link.snapshot.last_text}" if link.snapshot.last_text else "")
            self._report()
            if all(st.ready for st in self.status):
                return
            if time.monotonic() > deadline:
                waiting = [
                    f"{self.plans[st.drone_id].label} (sysid {st.sysid}): {st.stage}"
                    + (f"; last message {st.last_text!r}" if st.last_text else "")
                    for st in self.status if not st.ready
                ]
                raise VehicleError(
                    f"not ready after {self.timeout_s:g} s:\n  " + "\n  ".join(waiting),
                    hint="raise --timeout-s (real SITL needs ~42 s of vehicle time at speedup 1), or read the "
                    f"instance logs in {self.run_dir}",
                )
            await asyncio.sleep(0.1)

    def _stopped_from_outside(self) -> bool:
        try:
            return read_state(self.run_dir).stopping
        except VehicleError:
            return True  # the state file is gone: sitl-down removed it

    async def watch(self, poll_s: float = 0.5) -> None:
        """Return when the swarm was stopped from outside (sitl-down); raise when an instance dies.

        Raises:
            VehicleError: an instance exited while the swarm was up (drone, exit code, last log lines).
        """
        self._release_links()  # free the status ports for sitl-status while we only watch processes
        while True:
            crashed = self.crashed()
            if crashed:
                if self._stopped_from_outside():
                    return
                raise self.crash_error(crashed, "while the swarm was up")
            await asyncio.sleep(poll_s)


# ---------------------------------------------------------------------------------------------- status
@dataclass
class InstanceReport:
    """One row of ``sitl-status``."""

    drone_id: int
    sysid: int
    pid: int
    alive: bool
    ready: bool
    link: str
    mode: str | None
    armed: bool | None
    pos_m: list[float] | None
    alt_m: float | None
    stage: str
    mavsdk_url: str
    log_path: str


class _ReportBase(TypedDict):
    """The ``InstanceReport`` fields known before listening."""

    drone_id: int
    sysid: int
    pid: int
    alive: bool
    mavsdk_url: str
    log_path: str


async def query_fleet(state: FleetState, timeout_s: float = 3.0) -> list[InstanceReport]:
    """Listen on every live instance's status port until it reported position (or ``timeout_s`` passed).

    An instance counts as alive only when ``check_instance`` shows its pid is still the process sitl-up started.
    """
    from swarmctl.sitl.probe import StatusLink

    async def one(inst: InstanceState) -> InstanceReport:
        check = check_instance(inst, surrogate=state.surrogate, binary=state.binary)
        alive = check.verdict == "ours"
        base = _ReportBase(drone_id=inst.drone_id, sysid=inst.sysid, pid=inst.pid, alive=alive,
                    mavsdk_url=inst.mavsdk_url, log_path=inst.log_path)
        if not alive:
            stage = "process not running" if check.verdict == "exited" else \
                "not the process sitl-up started: " + check.detail.removeprefix(f"{inst.label}: ")
            return InstanceReport(**base, ready=False, link="down", mode=None, armed=None, pos_m=None, alt_m=None,
                                  stage=stage)
        try:
            link = await StatusLink.open(inst.status_port, f"uav_{inst.drone_id}")
        except VehicleError:
            return InstanceReport(**base, ready=False, link=f"busy (127.0.0.1:{inst.status_port})", mode=None,
                                  armed=None, pos_m=None, alt_m=None, stage="status port held by another client")
        try:
            end = time.monotonic() + timeout_s
            while time.monotonic() < end:
                s = link.snapshot
                if s.ready_without_guided and s.lat_deg is not None:
                    break
                link.changed.clear()
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(link.changed.wait(), 0.2)
        finally:
            link.close()
        s = link.snapshot
        pos = None
        if s.lat_deg is not None and s.lon_deg is not None and s.alt_m is not None:  # set together
            pos = [round(v, 3) for v in mission_frame_xy(state.origin, s.lat_deg, s.lon_deg, s.alt_m)]
        return InstanceReport(
            **base, ready=s.ready_without_guided, link="ok" if s.heartbeat_at is not None else "silent",
            mode=s.mode, armed=s.armed if s.heartbeat_at is not None else None, pos_m=pos,
            alt_m=round(s.relative_alt_m, 3) if s.relative_alt_m is not None else None, stage=s.stage(),
        )

    return list(await asyncio.gather(*(one(i) for i in state.instances)))
