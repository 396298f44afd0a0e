"""Port ownership: find, before a swarm starts, every port it needs that something else already uses.

Two kinds of use, both on this machine:

- **Bound ports**: a real bind probe (``bind`` on the address the swarm will use, then close), UDP or TCP.
  This finds any listener, e.g. a ``fly`` connected to a flight link, a ``sitl-status`` on a status link, or
  another ArduCopter SITL with the same ``-I`` on its RC-input port.
- **Client links**: a SITL instance (and the surrogate copter) *sends* to its flight and status ports from a
  connected UDP socket of its own and binds nothing there, so a bind probe cannot see a running swarm that no
  client is attached to. Its sockets are in ``/proc/net/udp`` with the port as their *remote* address; any
  such socket means another vehicle already talks to that port, and two swarms on one port would be two
  vehicles on one link.

The owner of a port (pid and command line, and the run directory when it is a ``sitl-up`` instance) is
looked up through ``/proc/PID/fd`` when there is a conflict; it is left out when not readable.
"""

from __future__ import annotations

import errno
import os
import socket
import struct
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from swarmctl.sitl.processes import describe_argv, proc_cmdline

Proto = Literal["udp", "tcp"]
TCP_LISTEN = 0x0A


@dataclass(frozen=True)
class PortUse:
    """One port a planned instance needs."""

    label: str
    """The instance, e.g. ``uav_1`` or ``uav_1 (-I 1)``."""
    proto: Proto
    host: str
    """The address probed: ``127.0.0.1`` for swarmctl's links, ``0.0.0.0`` for what SITL binds on all interfaces."""
    port: int
    what: str
    """What the port is for, e.g. ``flight link``."""
    client_link: bool = False
    """The vehicle sends to this port (``udpclient``): also look for other senders to it."""


@dataclass(frozen=True)
class SocketEntry:
    """One line of ``/proc/net/{udp,udp6,tcp,tcp6}``."""

    proto: Proto
    local: tuple[str, int]
    remote: tuple[str, int]
    state: int
    inode: int


def _decode(addr: str) -> tuple[str, int]:
    """``0100007F:38BC`` -> ``('127.0.0.1', 14524)``; IPv6 entries (four native-order words) too, an IPv4-mapped
    one as its IPv4 address."""
    host_hex, port_hex = addr.split(":")
    words = b"".join(struct.pack("=I", int(host_hex[i:i + 8], 16)) for i in range(0, len(host_hex), 8))
    if len(words) == 4:
        return socket.inet_ntop(socket.AF_INET, words), int(port_hex, 16)
    host = socket.inet_ntop(socket.AF_INET6, words)
    if host.startswith("::ffff:") and "." in host:
        host = host[len("::ffff:"):]
    return host, int(port_hex, 16)


def read_sockets(proto: Proto) -> list[SocketEntry]:
    """Every socket of ``proto`` in this network namespace (IPv4 and IPv6), from ``/proc/net``."""
    out = []
    for path in (Path(f"/proc/net/{proto}"), Path(f"/proc/net/{proto}6")):
        try:
            lines = path.read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            parts = line.split()
            if len(parts) < 10:
                continue
            try:
                out.append(SocketEntry(proto, _decode(parts[1]), _decode(parts[2]), int(parts[3], 16), int(parts[9])))
            except ValueError:
                continue
    return out


def pids_of_sockets(inodes: Iterable[int]) -> dict[int, int]:
    """Socket inode -> the (lowest) pid holding it, for the ones whose holder this user may look at."""
    want = {f"socket:[{i}]": i for i in inodes}
    found: dict[int, int] = {}
    if not want:
        return found
    pids = sorted(int(e.name) for e in os.scandir("/proc") if e.name.isdigit())
    for pid in pids:
        try:
            fds = list(os.scandir(f"/proc/{pid}/fd"))
        except OSError:
            continue
        for fd in fds:
            try:
                inode = want.get(os.readlink(fd.path))
            except OSError:
                continue
            if inode is not None:
                found.setdefault(inode, pid)
        if len(found) == len(want):
            break
    return found


def describe_owner(pid: int) -> str:
    """``pid 123 (python -m swarmctl.sitl.surrogate_copter -I 0 ...; run dir /x)``: the run directory when the
    process works in a ``sitl-up`` instance directory (``RUN_DIR/uav_N`` beside a state file)."""
    text = f"pid {pid} ({describe_argv(proc_cmdline(pid), 100)}"
    try:
        cwd = Path(os.readlink(f"/proc/{pid}/cwd"))
    except OSError:
        cwd = None
    if cwd is not None and cwd.name.startswith("uav_") and (cwd.parent / "state.json").exists():
        text += f"; run dir {cwd.parent}"
    return text + ")"


def udp_port_owner(port: int) -> str | None:
    """``describe_owner`` of the process holding local UDP ``port`` (any address), None if not found or readable."""
    inodes = [e.inode for e in read_sockets("udp") if e.local[1] == port]
    pid = next(iter(pids_of_sockets(inodes).values()), None)
    return None if pid is None else describe_owner(pid)


def probe(proto: Proto, host: str, port: int) -> str | None:
    """Bind ``host:port`` and close it again: None if that worked, else why not (``in use``, ...).

    TCP probes set SO_REUSEADDR, so a connection in TIME_WAIT does not count (the listener a SITL would open sets
    it too); UDP probes do not, so any UDP socket on the port counts.
    """
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM if proto == "udp" else socket.SOCK_STREAM)
    try:
        if proto == "tcp":
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind((host, port))
    except OSError as err:
        if err.errno == errno.EADDRINUSE:
            return "is in use"
        if err.errno == errno.EACCES:
            return "cannot be bound (permission denied; ports below 1024 need root)"
        return f"cannot be bound ({err.strerror})"
    finally:
        s.close()
    return None


def _holders(sockets: Sequence[SocketEntry], use: PortUse) -> list[int]:
    """Inodes of the sockets bound to ``use``'s port (any local address; TCP: listeners)."""
    return [e.inode for e in sockets if e.proto == use.proto and e.local[1] == use.port
            and (use.proto == "udp" or e.state == TCP_LISTEN)]


def port_problems(uses: Sequence[PortUse]) -> list[str]:
    """One line per port of ``uses`` that is taken: bound by another socket, or (client links) already the
    destination of another process's connected UDP socket. Empty if all are free."""
    problems: list[tuple[PortUse, str, int | None]] = []  # (use, what is wrong, a socket inode to name the owner)
    udp: list[SocketEntry] | None = None
    sockets: dict[Proto, list[SocketEntry]] = {}
    for use in uses:
        why = probe(use.proto, use.host, use.port)
        if why is not None:
            if use.proto not in sockets:
                sockets[use.proto] = read_sockets(use.proto)
            holders = _holders(sockets[use.proto], use)
            problems.append((use, why, holders[0] if holders else None))
            continue
        if use.client_link:
            if udp is None:
                udp = read_sockets("udp")
            senders = [e.inode for e in udp if e.remote == ("127.0.0.1", use.port)]
            if senders:
                problems.append((use, "is in use: another vehicle already sends to it", senders[0]))
    owners = pids_of_sockets({inode for _, _, inode in problems if inode is not None})
    lines = []
    for use, why, inode in problems:
        line = f"{use.label}: {use.proto} {use.host}:{use.port} ({use.what}) {why}"
        pid = owners.get(inode) if inode is not None else None
        if pid is not None:
            line += (" from " if why.startswith("is in use: another") else " by ") + describe_owner(pid)
        lines.append(line)
    return lines
