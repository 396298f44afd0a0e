"""Find, download, cache and verify ArduPilot's publicly built ArduCopter SITL binary.

Resolution order (``resolve_binary``):

1. an explicit path (``--binary PATH``);
2. the environment variable ``SWARMCTL_SITL_BINARY``;
3. the cache entry for the requested version (its SHA-256 checksums verified on every use);
4. a download from ArduPilot's firmware server, which becomes the cache entry.

A download fetches ``{base}/Copter/<version>/<board>/arducopter`` with the ``firmware-version.txt`` and
``git-version.txt`` beside it, plus ArduPilot's ``Tools/autotest/default_params/copter.parm`` at the same git
commit from ArduPilot's public source repository: the binary embeds no default parameters and won't arm without
them. The firmware server publishes no checksums, so the SHA-256 recorded in the manifest is computed here, at
download time, and guards the cache against later changes.

A partial or failed download never becomes a cache entry: every file goes to a temp file in a staging directory
next to the entry (written, fsynced, renamed), the manifest is written last, and only a complete staging
directory is renamed into place. A failed ``--force`` download leaves the previous entry as it was.

Cache layout (``docs/sitl-binaries.md``)::

    <cache root>/sitl/<version>/<board>/{arducopter, copter.parm, firmware-version.txt, git-version.txt,
                                         manifest.json}
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import http.client
import json
import os
import platform
import re
import shutil
import socket
import stat
import sys
import tempfile
import urllib.error
import urllib.parse
import urllib.request
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any, Literal, Protocol

from swarmctl import __version__
from swarmctl.errors import MissionError, VehicleError

DEFAULT_BASE_URL = "https://firmware.ardupilot.org"
DEFAULT_PARAMS_BASE_URL = "https://raw.githubusercontent.com/ArduPilot/ardupilot"
DEFAULT_VERSION = "stable"
DEFAULT_TIMEOUT_S = 30.0

ENV_BINARY = "SWARMCTL_SITL_BINARY"
ENV_BASE_URL = "SWARMCTL_SITL_BASE_URL"
ENV_PARAMS_BASE_URL = "SWARMCTL_SITL_PARAMS_BASE_URL"
ENV_CACHE_DIR = "SWARMCTL_CACHE_DIR"

BINARY_NAME = "arducopter"
PARAMS_NAME = "copter.parm"
FIRMWARE_VERSION_NAME = "firmware-version.txt"
GIT_VERSION_NAME = "git-version.txt"
MANIFEST_NAME = "manifest.json"
MANIFEST_SCHEMA = 1
PARAMS_REPO_PATH = "Tools/autotest/default_params/copter.parm"

BOARD_X86_64 = "SITL_x86_64_linux_gnu"
BOARD_ARMHF = "SITL_arm_linux_gnueabihf"

BUILD_FROM_SOURCE_HINT = (
    "pass an arducopter you have with --binary PATH (or set SWARMCTL_SITL_BINARY), or build SITL from source: "
    "git clone --recurse-submodules https://github.com/ArduPilot/ardupilot && cd ardupilot && "
    "./waf configure --board sitl && ./waf copter  (the binary is build/sitl/bin/arducopter)"
)

_VERSION_RE = re.compile(r"^(stable|beta|latest|stable-\d+\.\d+\.\d+)$")
_GIT_SHA_RE = re.compile(r"^commit\s+([0-9a-f]{7,40})\b", re.MULTILINE)
_APMVERSION_RE = re.compile(r"^APMVERSION:\s*(.+?)\s*$", re.MULTILINE)
_SEMVER_RE = re.compile(r"(\d+\.\d+\.\d+)")
_PARAM_LINE_RE = re.compile(r"^[A-Z][A-Z0-9_]*[\s,]+[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?(\s|$)")
_CHUNK_BYTES = 64 * 1024

# What each board's ELF header says (EI_CLASS: 1 = 32-bit, 2 = 64-bit; e_machine: 62 = x86-64, 40 = ARM).
_ELF_EXPECTED: dict[str, tuple[int, int, str]] = {
    BOARD_X86_64: (2, 62, "64-bit x86-64"),
    BOARD_ARMHF: (1, 40, "32-bit ARM"),
}
_ELF_MACHINES = {3: "32-bit x86", 40: "ARM", 62: "x86-64", 183: "AArch64", 243: "RISC-V"}

Source = Literal["flag", "env", "cache", "download"]


class DownloadProgress(Protocol):
    """Receives download progress; the CLI draws a rich progress bar from it. Library code never prints."""

    def begin(self, label: str, total_bytes: int | None) -> None:
        """A file download starts; ``total_bytes`` is the Content-Length, or None when the server sent none."""

    def advance(self, n_bytes: int) -> None:
        """``n_bytes`` more bytes of the current file arrived."""

    def end(self) -> None:
        """The current file download ended (completed or failed)."""


@dataclass(frozen=True)
class ResolvedBinary:
    """An arducopter binary ready to run, and where it came from.

    Attributes:
        path: the executable.
        defaults_parm_path: ArduPilot's ``copter.parm`` for this binary (pass it to ``--defaults``), or None for
            an explicit binary with no ``copter.parm`` beside it or in its source tree.
        version: the requested version (``stable``, ``beta``, ``latest``, ``stable-X.Y.Z``), or ``custom`` for
            a binary given by path.
        firmware_version: the content of ``firmware-version.txt`` (e.g. ``4.6.3-FIRMWARE_VERSION_TYPE_OFFICIAL``),
            or None for a custom binary.
        git_sha: the ArduPilot commit it was built from (for a custom binary the 8 hex digits of its boot
            banner, see ``embedded_banner``), or None.
        sha256: the binary's SHA-256 (hex), checked against the manifest for cached binaries.
        source: ``flag``, ``env``, ``cache`` or ``download``.
        manifest_path: the cache manifest, or None for a custom binary.
        apm_version: the ``APMVERSION:`` line of ``git-version.txt`` (e.g. ``ArduCopter V4.6.3``), for a
            custom binary its boot banner's version (``ArduCopter V4.7.0-dev``), or None.
    """

    path: Path
    defaults_parm_path: Path | None
    version: str
    firmware_version: str | None
    git_sha: str | None
    sha256: str
    source: Source
    manifest_path: Path | None = None
    apm_version: str | None = None

    def describe(self) -> str:
        """One line for logs and the SITL state file, e.g. ``ArduCopter V4.6.3 (stable, git 3fc7011a)``."""
        if self.version == "custom":
            if self.apm_version:  # the banner found in the binary, e.g. 'ArduCopter V4.7.0-dev'
                git = f"git {self.git_sha[:8]}, " if self.git_sha else ""
                return f"{self.apm_version} (custom {self.path}, {git}sha256 {self.sha256[:12]})"
            return f"custom arducopter {self.path} (sha256 {self.sha256[:12]})"
        name = self.apm_version or self.firmware_version or "ArduCopter"
        git = f", git {self.git_sha[:8]}" if self.git_sha else ""
        return f"{name} ({self.version}{git})"


def check_version(version: str) -> str:
    """Return ``version`` if the firmware server has folders of that form, else raise MissionError (exit 2)."""
    if not _VERSION_RE.match(version):
        raise MissionError(
            f"--version {version!r} is not a SITL release",
            hint="use stable, beta, latest, or a pinned release such as stable-4.6.3",
        )
    return version


def sitl_board(machine: str | None = None, system: str | None = None) -> str:
    """The firmware server's SITL board folder for this machine (``platform.machine()`` by default).

    There is no aarch64 SITL build: 64-bit ARM machines get the statically linked 32-bit ``armhf`` build, which
    runs where the kernel can execute 32-bit ARM code (Raspberry Pi OS does; some ARM servers can't).
    """
    system = system if system is not None else sys.platform
    if not system.startswith("linux"):
        raise VehicleError(
            f"ArduPilot publishes SITL binaries for Linux only; this is {system!r}",
            hint=BUILD_FROM_SOURCE_HINT,
        )
    arch = (machine if machine is not None else platform.machine()).lower()
    if arch in ("x86_64", "amd64"):
        return BOARD_X86_64
    if arch.startswith("arm") or arch in ("aarch64", "arm64"):
        return BOARD_ARMHF
    raise VehicleError(
        f"ArduPilot publishes no SITL binary for this machine ({arch!r})", hint=BUILD_FROM_SOURCE_HINT
    )


def default_cache_root(env: Mapping[str, str] | None = None) -> Path:
    """swarmctl's cache root: ``$SWARMCTL_CACHE_DIR``, else ``$XDG_CACHE_HOME/swarmctl``, else ``~/.cache/swarmctl``.

    A relative ``XDG_CACHE_HOME`` is ignored, as the XDG base directory spec says.
    """
    env = os.environ if env is None else env
    if env.get(ENV_CACHE_DIR):
        return Path(env[ENV_CACHE_DIR]).expanduser()
    xdg = env.get("XDG_CACHE_HOME", "")
    if xdg and Path(xdg).is_absolute():
        return Path(xdg) / "swarmctl"
    return Path.home() / ".cache" / "swarmctl"


def cache_entry_dir(cache_root: Path, version: str, board: str) -> Path:
    """Where one version's files live: ``<cache root>/sitl/<version>/<board>``."""
    return cache_root / "sitl" / version / board


def sha256_file(path: Path) -> str:
    """SHA-256 of a file, hex."""
    h = hashlib.sha256()
    with path.open("rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def parse_git_version(text: str, url: str) -> tuple[str | None, str | None]:
    """The commit sha and the ``APMVERSION:`` value from a ``git-version.txt`` (either may be None)."""
    sha = _GIT_SHA_RE.search(text)
    apm = _APMVERSION_RE.search(text)
    if sha is None and apm is None:
        raise VehicleError(
            f"{url} is not a git-version.txt (no 'commit <sha>' line and no 'APMVERSION:' line)",
            hint="check --base-url: it must point at a copy of ArduPilot's firmware server",
        )
    return (sha.group(1) if sha else None), (apm.group(1) if apm else None)


def params_ref(git_sha: str | None, apm_version: str | None, firmware_version: str, url: str) -> str:
    """The source-repo ref whose ``copter.parm`` matches the binary: its commit, else its ``Copter-X.Y.Z`` tag."""
    if git_sha:
        return git_sha
    for text in (apm_version or "", firmware_version):
        m = _SEMVER_RE.search(text)
        if m:
            return f"Copter-{m.group(1)}"
    raise VehicleError(
        f"{url} names no commit and no version, so the matching copter.parm can't be found",
        hint="check --base-url: it must point at a copy of ArduPilot's firmware server",
    )


def check_elf(path: Path, board: str, url: str) -> None:
    """Reject a download that is not an executable for ``board`` (an HTML error page, a wrong-arch build)."""
    with path.open("rb") as f:
        header = f.read(20)
    if len(header) < 20 or header[:4] != b"\x7fELF":
        start = header[:16].decode("ascii", "replace").strip()
        raise VehicleError(
            f"the file downloaded from {url} is not an ELF executable (it starts with {start!r})",
            hint="a proxy or captive portal may have answered instead of the firmware server; check --base-url. "
            "Otherwise " + BUILD_FROM_SOURCE_HINT,
        )
    want_class, want_machine, want_name = _ELF_EXPECTED[board]
    byteorder: Literal["little", "big"] = "big" if header[5] == 2 else "little"
    machine = int.from_bytes(header[18:20], byteorder)
    if header[4] != want_class or machine != want_machine:
        bits = {1: "32-bit", 2: "64-bit"}.get(header[4], "unknown-width")
        got = f"{bits} {_ELF_MACHINES.get(machine, f'machine {machine}')}"
        raise VehicleError(
            f"the binary downloaded from {url} is built for {got}, but {board} needs {want_name}",
            hint="check --base-url; " + BUILD_FROM_SOURCE_HINT,
        )


def check_parm_file(path: Path, url: str) -> None:
    """Reject a download that is not an ArduPilot parameter file (``NAME value`` lines)."""
    text = path.read_text(encoding="utf-8", errors="replace")
    lines = [ln.strip() for ln in text.splitlines()]
    n_params = sum(1 for ln in lines if _PARAM_LINE_RE.match(ln))
    if n_params == 0 or text.lstrip().startswith("<"):
        raise VehicleError(
            f"the file downloaded from {url} is not an ArduPilot parameter file (no 'NAME value' lines)",
            hint="check --params-base-url: it must serve raw files of ArduPilot's source repository",
        )


def _describe_reason(reason: object, timeout_s: float) -> str:
    """A plain phrase for why a connection failed."""
    if isinstance(reason, socket.gaierror):
        return f"host name lookup failed ({reason.strerror or reason}); this machine looks offline"
    if isinstance(reason, ConnectionRefusedError):
        return "connection refused"
    if isinstance(reason, TimeoutError | socket.timeout):
        return f"no answer within {timeout_s:g} s"
    if isinstance(reason, OSError) and reason.strerror:
        return reason.strerror
    return str(reason)


def _offline_hint(version: str) -> str:
    return (
        f"on a machine without internet access, copy a cache entry (`swarmctl sitl-fetch --version {version}` "
        "elsewhere, then copy <cache>/sitl/ over), or point --base-url/--params-base-url at a mirror "
        "(file:// works), or " + BUILD_FROM_SOURCE_HINT
    )


def _open_url(url: str, *, timeout_s: float, version: str) -> Any:
    """Open ``url`` for reading, turning every way it can fail into one VehicleError."""
    request = urllib.request.Request(url, headers={"User-Agent": f"swarmctl/{__version__}"})
    try:
        return urllib.request.urlopen(request, timeout=timeout_s)  # noqa: S310 (http, https and file are wanted)
    except urllib.error.HTTPError as err:
        err.close()
        if err.code == 404:
            raise VehicleError(
                f"{url} does not exist (HTTP 404 Not Found)",
                hint=f"check that --version {version} exists (stable, beta, latest, or a stable-X.Y.Z folder "
                "listed on the firmware server) and the base URLs; or " + BUILD_FROM_SOURCE_HINT,
            ) from None
        raise VehicleError(
            f"downloading {url} failed: HTTP {err.code} {err.reason}",
            hint="try again later; or " + BUILD_FROM_SOURCE_HINT,
        ) from None
    except urllib.error.URLError as err:
        if isinstance(err.reason, FileNotFoundError):
            raise VehicleError(
                f"{url} does not exist",
                hint=f"check the mirror and --version {version}; or {BUILD_FROM_SOURCE_HINT}",
            ) from None
        host = urllib.parse.urlsplit(url).netloc or url
        raise VehicleError(
            f"cannot reach {host} to download {url}: {_describe_reason(err.reason, timeout_s)}",
            hint=_offline_hint(version),
        ) from None
    except (TimeoutError, OSError, http.client.HTTPException) as err:
        raise VehicleError(
            f"downloading {url} failed: {_describe_reason(err, timeout_s)}", hint=_offline_hint(version)
        ) from None


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_atomic(dest: Path, data: bytes) -> None:
    """Write ``data`` to a temp file beside ``dest``, fsync it, then rename it to ``dest``."""
    fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".part")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, dest)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


_RETRY_HINT = "run the command again; nothing partial was cached. Or " + BUILD_FROM_SOURCE_HINT


def _copy_body(
    response: Any, f: Any, *, url: str, label: str, timeout_s: float, progress: DownloadProgress | None
) -> str:
    """Stream a response body into ``f``; return its SHA-256. A body shorter than its Content-Length fails."""
    length = response.headers.get("Content-Length")
    total_bytes = int(length) if length and length.isdigit() else None
    h = hashlib.sha256()
    n_bytes = 0
    if progress is not None:
        progress.begin(label, total_bytes)
    try:
        while True:
            try:
                # http.client returns b"" (no exception) when the server closes early; counted below.
                chunk = response.read(_CHUNK_BYTES)
            except http.client.IncompleteRead as err:
                chunk = err.partial
            except (TimeoutError, OSError, http.client.HTTPException) as err:
                raise VehicleError(
                    f"the connection broke while downloading {url} after {n_bytes} bytes: "
                    f"{_describe_reason(err, timeout_s)}",
                    hint=_RETRY_HINT,
                ) from None
            if not chunk:
                break
            f.write(chunk)
            h.update(chunk)
            n_bytes += len(chunk)
            if progress is not None:
                progress.advance(len(chunk))
    finally:
        if progress is not None:
            progress.end()
    if total_bytes is not None and n_bytes != total_bytes:
        raise VehicleError(
            f"the download of {url} was cut off: the server sent {n_bytes} of {total_bytes} bytes, "
            "then closed the connection",
            hint=_RETRY_HINT,
        )
    return h.hexdigest()


def download_file(
    url: str,
    dest: Path,
    *,
    timeout_s: float,
    version: str,
    progress: DownloadProgress | None = None,
    label: str | None = None,
) -> dict[str, Any]:
    """Download ``url`` to ``dest`` via a temp file in the same directory (fsync, then rename).

    Returns ``{"url", "sha256", "size_bytes"}``. A connection that ends before the announced Content-Length is
    an error, and on any error the temp file is removed and ``dest`` is not created.
    """
    with _open_url(url, timeout_s=timeout_s, version=version) as response:
        fd, tmp = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.", suffix=".part")
        try:
            with os.fdopen(fd, "wb") as f:
                digest = _copy_body(
                    response, f, url=url, label=label or dest.name, timeout_s=timeout_s, progress=progress
                )
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, dest)
        except BaseException:
            with contextlib.suppress(FileNotFoundError):
                os.unlink(tmp)
            raise
    return {"url": url, "sha256": digest, "size_bytes": dest.stat().st_size}


@contextlib.contextmanager
def _locked(version_dir: Path) -> Iterator[None]:
    """Hold an exclusive lock on one version's cache folder, so two processes never fetch it at once."""
    version_dir.mkdir(parents=True, exist_ok=True)
    try:
        lock_file = (version_dir / ".lock").open("a")
    except PermissionError:
        lock_file = None
    if lock_file is None:
        # A read-only shared cache: reading needs no lock, and a download fails later with a clear message.
        yield
        return
    with lock_file:
        fcntl.flock(lock_file.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock_file.fileno(), fcntl.LOCK_UN)


def _force_hint(version: str) -> str:
    return f"run `swarmctl sitl-fetch --version {version} --force` to download it again"


def load_cache_entry(entry_dir: Path, version: str, board: str) -> ResolvedBinary | None:
    """The verified cache entry in ``entry_dir``, or None if there is none (no manifest).

    Every file listed in the manifest is hashed and compared with its recorded SHA-256. A missing or changed
    file, or an unreadable manifest, raises VehicleError (exit 3) with a ``--force`` hint.
    """
    manifest_path = entry_dir / MANIFEST_NAME
    if not manifest_path.is_file():
        return None
    try:
        manifest = json.loads(manifest_path.read_text(encoding="utf-8"))
        files = manifest["files"]
        if manifest["schema"] != MANIFEST_SCHEMA or manifest["board"] != board:
            raise ValueError(f"schema {manifest['schema']!r}, board {manifest['board']!r}")
        records = {name: str(files[name]["sha256"]) for name in (BINARY_NAME, PARAMS_NAME)}
        records.update({name: str(rec["sha256"]) for name, rec in files.items()})
        if any("/" in name or name.startswith(".") for name in records):
            raise ValueError("a file name with a path in it")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise VehicleError(
            f"the SITL cache manifest {manifest_path} is unreadable or not swarmctl's ({type(err).__name__}: {err})",
            hint=_force_hint(version),
        ) from None
    for name, want in records.items():
        path = entry_dir / name
        if not path.is_file():
            raise VehicleError(f"the cached SITL file {path} is missing", hint=_force_hint(version))
        got = sha256_file(path)
        if got != want:
            raise VehicleError(
                f"the cached SITL file {path} changed after it was downloaded: its SHA-256 is {got[:16]}..., "
                f"the manifest recorded {want[:16]}...",
                hint=_force_hint(version),
            )
    binary = entry_dir / BINARY_NAME
    mode = binary.stat().st_mode
    if not mode & stat.S_IXUSR:
        # The content is verified; only the mode bit was lost (e.g. copied without -p).
        binary.chmod(mode | stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH)
    return ResolvedBinary(
        path=binary,
        defaults_parm_path=entry_dir / PARAMS_NAME,
        version=version,
        firmware_version=manifest.get("firmware_version"),
        git_sha=manifest.get("git_sha"),
        sha256=records[BINARY_NAME],
        source="cache",
        manifest_path=manifest_path,
        apm_version=manifest.get("apm_version"),
    )


def _download_entry(
    staging: Path,
    *,
    version: str,
    board: str,
    base_url: str,
    params_base_url: str,
    timeout_s: float,
    progress: DownloadProgress | None,
) -> None:
    """Download every file of one entry into ``staging`` and write its manifest there, last."""
    folder = f"{base_url.rstrip('/')}/Copter/{version}/{board}"
    files: dict[str, dict[str, Any]] = {}

    def get(name: str, url: str, label: str) -> Path:
        files[name] = download_file(
            url, staging / name, timeout_s=timeout_s, version=version, progress=progress, label=label
        )
        return staging / name

    # The small text files first: a wrong version or base URL fails before the big download.
    git_url = f"{folder}/{GIT_VERSION_NAME}"
    git_text = get(GIT_VERSION_NAME, git_url, GIT_VERSION_NAME).read_text(encoding="utf-8", errors="replace")
    git_sha, apm_version = parse_git_version(git_text, git_url)
    fw_text = get(FIRMWARE_VERSION_NAME, f"{folder}/{FIRMWARE_VERSION_NAME}", FIRMWARE_VERSION_NAME)
    firmware_version = fw_text.read_text(encoding="utf-8", errors="replace").strip()
    ref = params_ref(git_sha, apm_version, firmware_version, git_url)

    binary_url = f"{folder}/{BINARY_NAME}"
    binary = get(BINARY_NAME, binary_url, f"arducopter {version}")
    check_elf(binary, board, binary_url)
    binary.chmod(0o755)

    parm_url = f"{params_base_url.rstrip('/')}/{ref}/{PARAMS_REPO_PATH}"
    check_parm_file(get(PARAMS_NAME, parm_url, PARAMS_NAME), parm_url)

    manifest = {
        "schema": MANIFEST_SCHEMA,
        "version": version,
        "board": board,
        "firmware_version": firmware_version,
        "apm_version": apm_version,
        "git_sha": git_sha,
        "params_ref": ref,
        "fetched_at": datetime.now(UTC).isoformat(timespec="seconds"),
        "swarmctl_version": __version__,
        "files": files,
    }
    _write_atomic(staging / MANIFEST_NAME, (json.dumps(manifest, indent=2) + "\n").encode())
    _fsync_dir(staging)


def fetch_binary(
    version: str = DEFAULT_VERSION,
    *,
    force: bool = False,
    allow_download: bool = True,
    base_url: str | None = None,
    params_base_url: str | None = None,
    cache_dir: Path | None = None,
    progress: DownloadProgress | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    machine: str | None = None,
    env: Mapping[str, str] | None = None,
) -> ResolvedBinary:
    """The verified cache entry for ``version``, downloading it first if it is missing (or ``force``).

    Args:
        version: ``stable``, ``beta``, ``latest`` or ``stable-X.Y.Z``. ``stable``/``beta``/``latest`` are moving
            channels: the cache keeps what was fetched first until ``force``.
        force: download again even if a verified entry exists (also repairs a tampered entry).
        allow_download: if False and there is no cache entry, raise instead of downloading.
        base_url: firmware server (default ``$SWARMCTL_SITL_BASE_URL``, else firmware.ardupilot.org).
        params_base_url: raw-file base of ArduPilot's source repo (default ``$SWARMCTL_SITL_PARAMS_BASE_URL``,
            else raw.githubusercontent.com/ArduPilot/ardupilot).
        cache_dir: swarmctl's cache root (default ``default_cache_root()``); files go in ``<root>/sitl/...``.
        progress: receives download progress.
        timeout_s: socket timeout of every connect and read.
        machine: ``platform.machine()`` override (tests; fetching the other architecture's build).
        env: environment to read the ``SWARMCTL_*`` variables from (default ``os.environ``).

    Raises:
        MissionError: ``version`` is not of a known form (exit 2).
        VehicleError: offline, HTTP errors, a cut-off download, a file that is not what it should be, a cache
            entry that fails verification (exit 3). Each names the URL or file and carries a hint.
    """
    env = os.environ if env is None else env
    check_version(version)
    board = sitl_board(machine)
    base_url = base_url or env.get(ENV_BASE_URL) or DEFAULT_BASE_URL
    params_base_url = params_base_url or env.get(ENV_PARAMS_BASE_URL) or DEFAULT_PARAMS_BASE_URL
    cache_root = cache_dir.expanduser() if cache_dir is not None else default_cache_root(env)
    entry_dir = cache_entry_dir(cache_root, version, board)
    version_dir = entry_dir.parent
    try:
        with _locked(version_dir):
            if not force:
                cached = load_cache_entry(entry_dir, version, board)
                if cached is not None:
                    return cached
            if not allow_download:
                raise VehicleError(
                    f"no cached ArduCopter SITL {version} binary in {entry_dir}",
                    hint=f"run `swarmctl sitl-fetch --version {version}` first; or {BUILD_FROM_SOURCE_HINT}",
                )
            # We hold the lock, so any staging folder left here is from a process that died mid-download.
            for stale in version_dir.glob(f".incoming-{board}-*"):
                shutil.rmtree(stale, ignore_errors=True)
            staging = Path(tempfile.mkdtemp(dir=version_dir, prefix=f".incoming-{board}-"))
            try:
                _download_entry(
                    staging,
                    version=version,
                    board=board,
                    base_url=base_url,
                    params_base_url=params_base_url,
                    timeout_s=timeout_s,
                    progress=progress,
                )
                old: Path | None = None
                if entry_dir.exists():
                    old = Path(tempfile.mkdtemp(dir=version_dir, prefix=f".incoming-{board}-old-"))
                    os.replace(entry_dir, old / board)
                try:
                    os.replace(staging, entry_dir)
                except OSError:
                    if old is not None:
                        os.replace(old / board, entry_dir)
                    raise
                _fsync_dir(version_dir)
                if old is not None:
                    shutil.rmtree(old, ignore_errors=True)
            finally:
                if staging.exists():
                    shutil.rmtree(staging, ignore_errors=True)
    except OSError as err:  # permissions, a full disk, a file where a folder should be
        raise VehicleError(
            f"cannot write the SITL cache {cache_root}: {err.strerror or err} ({err.filename})",
            hint=f"pass --cache-dir DIR or set {ENV_CACHE_DIR} to a writable folder",
        ) from None
    entry = load_cache_entry(entry_dir, version, board)
    if entry is None:  # pragma: no cover - the rename above put a manifest there
        raise VehicleError(f"the SITL cache entry {entry_dir} vanished right after the download")
    return dataclasses.replace(entry, source="download")


def _explicit_defaults(binary: Path) -> Path | None:
    """ArduPilot's copter.parm for a binary given by path: beside it, or in the source tree it was built in."""
    beside = binary.parent / PARAMS_NAME
    if beside.is_file():
        return beside
    # A source build lives at <ardupilot>/build/sitl/bin/arducopter.
    parents = binary.parents
    if len(parents) >= 4 and parents[0].name == "bin" and parents[2].name == "build":
        in_tree = parents[3] / PARAMS_REPO_PATH
        if in_tree.is_file():
            return in_tree
    return None


_BANNER_RE = re.compile(rb"(ArduCopter V\d+\.\d+\.\d+[\w.-]*) \(([0-9a-f]{8})\)")


def embedded_banner(path: Path) -> tuple[str, str] | None:
    """The version banner ArduCopter prints at boot, read from the binary: ('ArduCopter V4.7.0-dev', '2598e9d4').

    None when the file holds no such string (not ArduCopter, or an unreadable file).
    """
    try:
        data = Path(path).read_bytes()
    except OSError:
        return None
    m = _BANNER_RE.search(data)
    if m is None:
        return None
    return m.group(1).decode(), m.group(2).decode()


def explicit_binary(path: Path, source: Literal["flag", "env"] = "flag") -> ResolvedBinary:
    """Check a binary given by ``--binary`` or ``SWARMCTL_SITL_BINARY``: it must be an executable file."""
    what = "--binary" if source == "flag" else ENV_BINARY
    p = path.expanduser().absolute()
    if not p.exists():
        raise VehicleError(
            f"{what} {p}: no such file",
            hint="pass the path of an arducopter SITL binary, or leave it out to use the downloaded one "
            "(`swarmctl sitl-fetch`); to build one: " + BUILD_FROM_SOURCE_HINT,
        )
    if not p.is_file():
        raise VehicleError(
            f"{what} {p} is a directory, not an arducopter binary",
            hint="a source build puts it at build/sitl/bin/arducopter",
        )
    if not os.access(p, os.X_OK):
        raise VehicleError(f"{what} {p} is not executable", hint=f"chmod +x {p}")
    banner = embedded_banner(p)
    return ResolvedBinary(
        path=p,
        defaults_parm_path=_explicit_defaults(p),
        version="custom",
        firmware_version=None,
        git_sha=banner[1] if banner else None,
        sha256=sha256_file(p),
        source=source,
        apm_version=banner[0] if banner else None,
    )


def resolve_binary(
    binary: Path | None = None,
    version: str = DEFAULT_VERSION,
    *,
    allow_download: bool = True,
    base_url: str | None = None,
    params_base_url: str | None = None,
    cache_dir: Path | None = None,
    progress: DownloadProgress | None = None,
    timeout_s: float = DEFAULT_TIMEOUT_S,
    machine: str | None = None,
    env: Mapping[str, str] | None = None,
) -> ResolvedBinary:
    """Find the arducopter to run: ``binary``, then ``$SWARMCTL_SITL_BINARY``, then the cache, then a download.

    See ``fetch_binary`` for the arguments after ``binary`` and the errors; a missing or non-executable
    explicit binary is a VehicleError (exit 3) naming the path.
    """
    env = os.environ if env is None else env
    if binary is not None:
        return explicit_binary(Path(binary), "flag")
    if env.get(ENV_BINARY):
        return explicit_binary(Path(env[ENV_BINARY]), "env")
    return fetch_binary(
        version,
        allow_download=allow_download,
        base_url=base_url,
        params_base_url=params_base_url,
        cache_dir=cache_dir,
        progress=progress,
        timeout_s=timeout_s,
        machine=machine,
        env=env,
    )
