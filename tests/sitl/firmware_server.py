"""A stand-in for ArduPilot's firmware server and GitHub's raw files, served by ``http.server`` on 127.0.0.1.

Test data only: the served ``arducopter`` is a small fake ELF, never a real binary. It can serve a file that
is cut off mid-way (Content-Length larger than what it sends, then the connection closes), answer 404 for
anything not published, or hang before answering. Every request path is recorded.

Used by tests/sitl/test_binaries.py and tests/cli/test_sitl_fetch_cmd.py (loaded by path: importlib mode).
"""

from __future__ import annotations

import random
import threading
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from urllib.parse import urlsplit

GIT_SHA = "3fc7011a11ea2e7ab04ba7d4cad0a2f5fc5d8a3e"
FIRMWARE_VERSION = "4.6.3-FIRMWARE_VERSION_TYPE_OFFICIAL"
GIT_VERSION_TXT = (
    f"commit {GIT_SHA}\nAuthor: A Developer <dev@example.org>\nDate:   Mon Sep 1 10:00:00 2025 +1000\n\n"
    "    Copter: 4.6.3 release\n\nAPMVERSION: ArduCopter V4.6.3\n"
)
COPTER_PARM = (
    b"FRAME_TYPE\t0\nFRAME_CLASS     1\n# we need small INS_ACC offsets so INS is recognised as being calibrated\n"
    b"INS_ACCOFFS_X   0.001\nINS_ACCSCAL_X   1.001\nRC1_MAX         2000.000000\n"
)

# EI_CLASS (1 = 32-bit, 2 = 64-bit) and e_machine (62 = x86-64, 40 = ARM) of each board's real binaries.
ELF_IDENT = {"SITL_x86_64_linux_gnu": (2, 62), "SITL_arm_linux_gnueabihf": (1, 40)}


def fake_elf(board: str = "SITL_x86_64_linux_gnu", size_bytes: int = 200_000, seed: int = 0) -> bytes:
    """Bytes with a valid ELF header for ``board`` followed by random filler: test data, not a program."""
    elf_class, machine = ELF_IDENT[board]
    header = b"\x7fELF" + bytes([elf_class, 1, 1]) + bytes(9) + (2).to_bytes(2, "little")
    header += machine.to_bytes(2, "little")
    return header + random.Random(seed).randbytes(size_bytes - len(header))


class FirmwareServer:
    """Serves ``files`` (URL path -> bytes); ``/fw`` plays firmware.ardupilot.org and ``/gh`` plays GitHub raw."""

    def __init__(self) -> None:
        self.files: dict[str, bytes] = {}
        self.die_mid_file: set[str] = set()
        self.hang: set[str] = set()
        self.requests: list[str] = []
        self._release = threading.Event()
        server = self

        class Handler(BaseHTTPRequestHandler):
            def do_GET(self) -> None:  # noqa: N802 (http.server's naming)
                path = urlsplit(self.path).path
                server.requests.append(path)
                if path in server.hang:
                    server._release.wait(10.0)
                    return
                body = server.files.get(path)
                if body is None:
                    self.send_error(404, "Not Found")
                    return
                self.send_response(200)
                self.send_header("Content-Type", "application/octet-stream")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                if path in server.die_mid_file:
                    # Announce the whole file, send half of it, then drop the connection.
                    self.wfile.write(body[: len(body) // 2])
                    self.wfile.flush()
                    self.close_connection = True
                    return
                self.wfile.write(body)

            def log_message(self, format: str, *args: object) -> None:  # noqa: A002
                """Log nothing: pytest's output stays clean, and ``server.requests`` records every request."""

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.thread = threading.Thread(target=self.httpd.serve_forever, args=(0.05,), daemon=True)

    @property
    def port(self) -> int:
        return self.httpd.server_address[1]

    @property
    def base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/fw"

    @property
    def params_base_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/gh"

    def folder(self, version: str = "stable", board: str = "SITL_x86_64_linux_gnu") -> str:
        return f"/fw/Copter/{version}/{board}"

    def parm_path(self, ref: str = GIT_SHA) -> str:
        return f"/gh/{ref}/Tools/autotest/default_params/copter.parm"

    def publish(
        self,
        version: str = "stable",
        board: str = "SITL_x86_64_linux_gnu",
        *,
        binary: bytes | None = None,
        git_version_txt: str = GIT_VERSION_TXT,
        firmware_version: str = FIRMWARE_VERSION,
        parm: bytes | None = COPTER_PARM,
        parm_ref: str = GIT_SHA,
    ) -> bytes:
        """Put one build's files on the server; returns the served binary."""
        binary = fake_elf(board) if binary is None else binary
        folder = self.folder(version, board)
        self.files[f"{folder}/arducopter"] = binary
        self.files[f"{folder}/git-version.txt"] = git_version_txt.encode()
        self.files[f"{folder}/firmware-version.txt"] = (firmware_version + "\n").encode()
        if parm is not None:
            self.files[self.parm_path(parm_ref)] = parm
        return binary

    def __enter__(self) -> FirmwareServer:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._release.set()
        self.httpd.shutdown()
        self.httpd.server_close()
        self.thread.join(5.0)
