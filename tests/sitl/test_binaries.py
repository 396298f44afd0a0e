"""Finding, downloading, caching and verifying SITL binaries, against a real HTTP server on 127.0.0.1.

The firmware server is never contacted: every URL points at ``FirmwareServer`` (tests/sitl/firmware_server.py),
a ``http.server`` in a thread that serves a small fake ELF as ``arducopter``.
"""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import socket
import stat
import threading
from datetime import datetime
from pathlib import Path

import pytest
from hypothesis import given
from hypothesis import strategies as st

from swarmctl.errors import MissionError, VehicleError
from swarmctl.sitl import binaries
from swarmctl.sitl.binaries import (
    BOARD_ARMHF,
    BOARD_X86_64,
    check_version,
    default_cache_root,
    fetch_binary,
    params_ref,
    parse_git_version,
    resolve_binary,
    sitl_board,
)

_spec = importlib.util.spec_from_file_location(
    "firmware_server", Path(__file__).with_name("firmware_server.py")
)
assert _spec is not None and _spec.loader is not None
fs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fs)

X86 = "x86_64"
ENTRY = Path("sitl") / "stable" / BOARD_X86_64


@pytest.fixture(autouse=True)
def _no_proxy(monkeypatch: pytest.MonkeyPatch) -> None:
    """urllib honours proxy variables; requests to the local server must go straight to it."""
    for name in ("http_proxy", "https_proxy", "all_proxy", "HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def server():
    with fs.FirmwareServer() as srv:
        yield srv


def fetch(srv, cache: Path, version: str = "stable", **kw):
    """fetch_binary against the local server, with an empty environment (no SWARMCTL_* from the caller)."""
    kw.setdefault("timeout_s", 5.0)
    return fetch_binary(
        version,
        base_url=srv.base_url,
        params_base_url=srv.params_base_url,
        cache_dir=cache,
        machine=X86,
        env={},
        **kw,
    )


def leftovers(cache: Path) -> list[str]:
    """Every file or folder under the cache apart from the per-version lock files."""
    return sorted(str(p.relative_to(cache)) for p in cache.rglob("*") if p.name != ".lock" and not p.is_dir())


def closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- download and cache ---------------------------------------------------------------------------------------


def test_download_then_cache_hit_without_a_second_request(server, tmp_path: Path) -> None:
    served = server.publish()
    first = fetch(server, tmp_path)
    assert first.source == "download"
    assert first.path == tmp_path / ENTRY / "arducopter"
    assert first.path.read_bytes() == served
    assert first.sha256 == hashlib.sha256(served).hexdigest()
    assert os.access(first.path, os.X_OK)
    assert first.defaults_parm_path == tmp_path / ENTRY / "copter.parm"
    assert first.defaults_parm_path.read_bytes() == fs.COPTER_PARM
    assert first.git_sha == fs.GIT_SHA
    assert first.firmware_version == fs.FIRMWARE_VERSION
    assert first.describe() == "ArduCopter V4.6.3 (stable, git 3fc7011a)"
    assert sorted(server.requests) == sorted(
        [
            f"{server.folder()}/git-version.txt",
            f"{server.folder()}/firmware-version.txt",
            f"{server.folder()}/arducopter",
            server.parm_path(),
        ]
    )
    n_requests = len(server.requests)

    second = fetch(server, tmp_path)
    assert second.source == "cache"
    assert len(server.requests) == n_requests, "a cache hit must not touch the network"
    assert (second.path, second.sha256, second.git_sha) == (first.path, first.sha256, first.git_sha)
    assert leftovers(tmp_path) == sorted(
        str(ENTRY / n)
        for n in ("arducopter", "copter.parm", "firmware-version.txt", "git-version.txt", "manifest.json")
    )


def test_manifest_records_versions_checksums_urls_and_time(server, tmp_path: Path) -> None:
    served = server.publish()
    before = datetime.now().astimezone()
    r = fetch(server, tmp_path)
    manifest = json.loads(r.manifest_path.read_text())
    assert manifest["schema"] == 1
    assert manifest["version"] == "stable"
    assert manifest["board"] == BOARD_X86_64
    assert manifest["firmware_version"] == fs.FIRMWARE_VERSION
    assert manifest["apm_version"] == "ArduCopter V4.6.3"
    assert manifest["git_sha"] == fs.GIT_SHA
    assert manifest["params_ref"] == fs.GIT_SHA
    fetched_at = datetime.fromisoformat(manifest["fetched_at"])
    assert fetched_at.tzinfo is not None and abs((fetched_at - before).total_seconds()) < 60
    bodies = {
        "arducopter": served,
        "copter.parm": fs.COPTER_PARM,
        "git-version.txt": fs.GIT_VERSION_TXT.encode(),
        "firmware-version.txt": (fs.FIRMWARE_VERSION + "\n").encode(),
    }
    assert set(manifest["files"]) == set(bodies)
    for name, body in bodies.items():
        rec = manifest["files"][name]
        assert rec["sha256"] == hashlib.sha256(body).hexdigest()
        assert rec["size_bytes"] == len(body)
    assert (
        manifest["files"]["arducopter"]["url"] == f"{server.base_url}/Copter/stable/{BOARD_X86_64}/arducopter"
    )
    assert manifest["files"]["copter.parm"]["url"] == (
        f"{server.params_base_url}/{fs.GIT_SHA}/Tools/autotest/default_params/copter.parm"
    )


def test_pinned_release_and_tag_fallback_for_the_params(server, tmp_path: Path) -> None:
    # A git-version.txt without a commit line: the params come from the release tag instead.
    server.publish("stable-4.6.3", git_version_txt="APMVERSION: ArduCopter V4.6.3\n", parm_ref="Copter-4.6.3")
    r = fetch(server, tmp_path, "stable-4.6.3")
    assert r.version == "stable-4.6.3"
    assert r.git_sha is None
    assert server.parm_path("Copter-4.6.3") in server.requests
    assert r.path == tmp_path / "sitl" / "stable-4.6.3" / BOARD_X86_64 / "arducopter"


def test_progress_hook_sees_every_byte(server, tmp_path: Path) -> None:
    served = server.publish()
    events: list[tuple[str, object]] = []

    class Recorder:
        def begin(self, label: str, total_bytes: int | None) -> None:
            events.append(("begin", (label, total_bytes)))

        def advance(self, n_bytes: int) -> None:
            events.append(("advance", n_bytes))

        def end(self) -> None:
            events.append(("end", None))

    fetch(server, tmp_path, progress=Recorder())
    begins = [v for k, v in events if k == "begin"]
    assert ("arducopter stable", len(served)) in begins
    assert len(begins) == 4 and sum(1 for k, _ in events if k == "end") == 4
    total_payload = len(served) + len(fs.COPTER_PARM) + len(fs.GIT_VERSION_TXT) + len(fs.FIRMWARE_VERSION) + 1
    assert sum(v for k, v in events if k == "advance") == total_payload


def test_file_url_mirror_works_offline(tmp_path: Path) -> None:
    mirror = tmp_path / "mirror"
    folder = mirror / "fw" / "Copter" / "stable" / BOARD_X86_64
    folder.mkdir(parents=True)
    (folder / "arducopter").write_bytes(fs.fake_elf())
    (folder / "git-version.txt").write_text(fs.GIT_VERSION_TXT)
    (folder / "firmware-version.txt").write_text(fs.FIRMWARE_VERSION + "\n")
    parm = mirror / "gh" / fs.GIT_SHA / "Tools" / "autotest" / "default_params" / "copter.parm"
    parm.parent.mkdir(parents=True)
    parm.write_bytes(fs.COPTER_PARM)
    r = fetch_binary(
        "stable",
        base_url=(mirror / "fw").as_uri(),
        params_base_url=(mirror / "gh").as_uri(),
        cache_dir=tmp_path / "cache",
        machine=X86,
        env={},
    )
    assert r.source == "download" and r.path.read_bytes() == fs.fake_elf()


def test_base_urls_and_cache_dir_come_from_the_environment(server, tmp_path: Path) -> None:
    server.publish()
    env = {
        "SWARMCTL_SITL_BASE_URL": server.base_url,
        "SWARMCTL_SITL_PARAMS_BASE_URL": server.params_base_url,
        "SWARMCTL_CACHE_DIR": str(tmp_path / "c"),
    }
    r = resolve_binary(None, "stable", machine=X86, env=env)
    assert r.source == "download" and r.path == tmp_path / "c" / ENTRY / "arducopter"


def test_concurrent_fetches_download_once(server, tmp_path: Path) -> None:
    server.publish()
    results: list[object] = []

    def worker() -> None:
        results.append(fetch(server, tmp_path))

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(30)
    assert sorted(r.source for r in results) == ["cache", "cache", "download"]
    assert len(server.requests) == 4


def test_stale_staging_folder_of_a_killed_fetch_is_removed(server, tmp_path: Path) -> None:
    server.publish()
    stale = tmp_path / "sitl" / "stable" / f".incoming-{BOARD_X86_64}-dead"
    stale.mkdir(parents=True)
    (stale / ".arducopter.x.part").write_bytes(b"\x7fELF half")
    fetch(server, tmp_path)
    assert not stale.exists()


# --- verification on every use --------------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["arducopter", "copter.parm", "git-version.txt"])
def test_a_changed_cache_file_is_refused_with_a_force_hint(server, tmp_path: Path, name: str) -> None:
    server.publish()
    fetch(server, tmp_path)
    target = tmp_path / ENTRY / name
    data = bytearray(target.read_bytes())
    data[len(data) // 2] ^= 0xFF
    target.write_bytes(bytes(data))
    with pytest.raises(
        VehicleError, match=rf"cached SITL file .*{name} changed after it was downloaded"
    ) as exc:
        fetch(server, tmp_path)
    assert exc.value.exit_code == 3
    assert "swarmctl sitl-fetch --version stable --force" in exc.value.hint
    # The hint works: --force downloads a good copy again.
    repaired = fetch(server, tmp_path, force=True)
    assert repaired.source == "download"
    assert fetch(server, tmp_path).source == "cache"


def test_a_missing_cache_file_or_bad_manifest_is_refused(server, tmp_path: Path) -> None:
    server.publish()
    fetch(server, tmp_path)
    (tmp_path / ENTRY / "copter.parm").unlink()
    with pytest.raises(VehicleError, match=r"cached SITL file .*copter\.parm is missing"):
        fetch(server, tmp_path)
    fetch(server, tmp_path, force=True)
    (tmp_path / ENTRY / "manifest.json").write_text("{not json")
    with pytest.raises(VehicleError, match=r"manifest .*manifest\.json is unreadable") as exc:
        fetch(server, tmp_path)
    assert "--force" in exc.value.hint
    fetch(server, tmp_path, force=True)
    manifest_path = tmp_path / ENTRY / "manifest.json"
    manifest = json.loads(manifest_path.read_text())
    manifest["files"]["../../../etc/hostname"] = {"sha256": "0" * 64, "url": "x", "size_bytes": 1}
    manifest_path.write_text(json.dumps(manifest))
    with pytest.raises(
        VehicleError, match=r"unreadable or not swarmctl's \(ValueError: a file name with a path"
    ):
        fetch(server, tmp_path)


def test_arm_machines_get_the_armhf_build(server, tmp_path: Path) -> None:
    served = server.publish(board=BOARD_ARMHF, binary=fs.fake_elf(BOARD_ARMHF))
    r = fetch_binary(
        "stable",
        base_url=server.base_url,
        params_base_url=server.params_base_url,
        cache_dir=tmp_path,
        machine="aarch64",
        env={},
    )
    assert r.path == tmp_path / "sitl" / "stable" / BOARD_ARMHF / "arducopter"
    assert r.path.read_bytes() == served


def test_verified_binary_that_lost_its_exec_bit_gets_it_back(server, tmp_path: Path) -> None:
    server.publish()
    path = fetch(server, tmp_path).path
    path.chmod(0o644)
    assert fetch(server, tmp_path).source == "cache"
    assert path.stat().st_mode & stat.S_IXUSR


# --- failure modes: one clear message, exit 3, and nothing partial in the cache ---------------------------------


def test_server_dying_mid_file_leaves_no_entry_and_no_temp_file(server, tmp_path: Path) -> None:
    served = server.publish()
    server.die_mid_file.add(f"{server.folder()}/arducopter")
    with pytest.raises(
        VehicleError, match=rf"arducopter was cut off: the server sent {len(served) // 2} of "
    ):
        fetch(server, tmp_path)
    assert leftovers(tmp_path) == []
    assert not (tmp_path / ENTRY).exists()


def test_failed_forced_download_keeps_the_previous_entry(server, tmp_path: Path) -> None:
    served = server.publish()
    good = fetch(server, tmp_path)
    server.die_mid_file.add(f"{server.folder()}/arducopter")
    with pytest.raises(VehicleError, match="cut off"):
        fetch(server, tmp_path, force=True)
    kept = fetch(server, tmp_path)
    assert kept.source == "cache" and kept.sha256 == good.sha256 == hashlib.sha256(served).hexdigest()
    assert not list((tmp_path / "sitl" / "stable").glob(".incoming-*"))


def test_html_page_instead_of_the_binary_is_rejected(server, tmp_path: Path) -> None:
    server.publish(binary=b"<!DOCTYPE html><html><body>Please log in to the Wi-Fi</body></html>")
    with pytest.raises(
        VehicleError, match=r"arducopter is not an ELF executable \(it starts with '<!DOCTYPE"
    ) as exc:
        fetch(server, tmp_path)
    assert "--base-url" in exc.value.hint and "--binary" in exc.value.hint
    assert leftovers(tmp_path) == []


def test_binary_for_another_architecture_is_rejected(server, tmp_path: Path) -> None:
    server.publish(binary=fs.fake_elf(BOARD_ARMHF))
    with pytest.raises(
        VehicleError, match=r"built for 32-bit ARM, but SITL_x86_64_linux_gnu needs 64-bit x86-64"
    ):
        fetch(server, tmp_path)
    assert leftovers(tmp_path) == []


def test_params_that_are_not_a_parameter_file_are_rejected(server, tmp_path: Path) -> None:
    server.publish(parm=b"<html>404: Not Found</html>")
    with pytest.raises(VehicleError, match=r"copter\.parm is not an ArduPilot parameter file"):
        fetch(server, tmp_path)
    assert leftovers(tmp_path) == []


def test_404_names_the_url(server, tmp_path: Path) -> None:
    server.publish()
    url = f"{server.base_url}/Copter/stable-9.9.9/{BOARD_X86_64}/git-version.txt"
    with pytest.raises(VehicleError, match=rf"^{url} does not exist \(HTTP 404 Not Found\)$") as exc:
        fetch(server, tmp_path, "stable-9.9.9")
    assert exc.value.exit_code == 3
    assert "--version stable-9.9.9" in exc.value.hint
    assert "./waf configure --board sitl" in exc.value.hint and "--binary" in exc.value.hint
    assert leftovers(tmp_path) == []


def test_missing_params_file_is_a_404_naming_its_url(server, tmp_path: Path) -> None:
    server.publish(parm=None)
    with pytest.raises(
        VehicleError, match=rf"/gh/{fs.GIT_SHA}/Tools/autotest/default_params/copter\.parm does not"
    ):
        fetch(server, tmp_path)
    assert leftovers(tmp_path) == []


def test_offline_gives_one_clear_message(tmp_path: Path) -> None:
    port = closed_port()
    with pytest.raises(
        VehicleError, match=rf"^cannot reach 127\.0\.0\.1:{port} to download .*: connection refused$"
    ) as exc:
        fetch_binary(
            "stable",
            base_url=f"http://127.0.0.1:{port}",
            params_base_url=f"http://127.0.0.1:{port}",
            cache_dir=tmp_path,
            machine=X86,
            env={},
        )
    assert exc.value.exit_code == 3
    for text in ("--binary", "git clone --recurse-submodules", "./waf copter", "build/sitl/bin/arducopter"):
        assert text in exc.value.hint
    assert leftovers(tmp_path) == []


def test_a_server_that_never_answers_times_out(server, tmp_path: Path) -> None:
    server.publish()
    server.hang.add(f"{server.folder()}/git-version.txt")
    with pytest.raises(VehicleError, match=r"git-version\.txt failed: no answer within 0\.3 s"):
        fetch(server, tmp_path, timeout_s=0.3)


def test_dns_failure_reads_as_offline() -> None:
    reason = socket.gaierror(socket.EAI_NONAME, "Name or service not known")
    assert binaries._describe_reason(reason, 30.0).startswith(
        "host name lookup failed (Name or service not known)"
    )


def test_no_download_allowed_and_nothing_cached(server, tmp_path: Path) -> None:
    with pytest.raises(VehicleError, match=r"no cached ArduCopter SITL stable binary") as exc:
        fetch(server, tmp_path, allow_download=False)
    assert "swarmctl sitl-fetch --version stable" in exc.value.hint
    assert server.requests == []
    server.publish()
    fetch(server, tmp_path)
    assert fetch(server, tmp_path, allow_download=False).source == "cache"


def test_unwritable_cache_is_a_clear_error(server, tmp_path: Path) -> None:
    server.publish()
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(VehicleError, match=rf"^cannot write the SITL cache {blocker}/cache: .*a-file") as exc:
        fetch(server, blocker / "cache")
    assert "--cache-dir" in exc.value.hint
    if os.geteuid() == 0:
        return  # root ignores directory permissions; the case above still ran
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        with pytest.raises(VehicleError, match=r"cannot write the SITL cache"):
            fetch(server, ro)
    finally:
        ro.chmod(0o700)


# --- resolution order -----------------------------------------------------------------------------------------


def make_executable(path: Path, data: bytes = b"#!/bin/sh\nexit 0\n") -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    path.chmod(0o755)
    return path


def test_flag_beats_env_beats_cache(server, tmp_path: Path) -> None:
    server.publish()
    flag = make_executable(tmp_path / "flag" / "arducopter")
    env_bin = make_executable(tmp_path / "env" / "arducopter", b"#!/bin/sh\nexit 1\n")
    env = {"SWARMCTL_SITL_BINARY": str(env_bin)}
    kw = {"base_url": server.base_url, "params_base_url": server.params_base_url, "cache_dir": tmp_path / "c"}
    r = resolve_binary(flag, "stable", env=env, machine=X86, **kw)
    assert (r.source, r.path, r.version) == ("flag", flag, "custom")
    assert r.sha256 == hashlib.sha256(flag.read_bytes()).hexdigest()
    r = resolve_binary(None, "stable", env=env, machine=X86, **kw)
    assert (r.source, r.path) == ("env", env_bin)
    assert server.requests == []
    assert (
        resolve_binary(None, "stable", env={"SWARMCTL_SITL_BINARY": ""}, machine=X86, **kw).source
        == "download"
    )
    assert resolve_binary(None, "stable", env={}, machine=X86, **kw).source == "cache"


def test_missing_explicit_binary_names_the_path(tmp_path: Path) -> None:
    missing = tmp_path / "nope" / "arducopter"
    with pytest.raises(VehicleError, match=rf"^--binary {missing}: no such file$") as exc:
        resolve_binary(missing, env={})
    assert exc.value.exit_code == 3 and "./waf copter" in exc.value.hint
    with pytest.raises(VehicleError, match=rf"^SWARMCTL_SITL_BINARY {missing}: no such file$"):
        resolve_binary(None, env={"SWARMCTL_SITL_BINARY": str(missing)})


def test_non_executable_or_directory_binary_is_refused(tmp_path: Path) -> None:
    plain = tmp_path / "arducopter"
    plain.write_bytes(b"\x7fELF")
    plain.chmod(0o644)
    if os.access(plain, os.X_OK):
        pytest.skip("this user can execute anything (root)")
    with pytest.raises(VehicleError, match=r"is not executable") as exc:
        resolve_binary(plain, env={})
    assert exc.value.hint == f"chmod +x {plain}"
    with pytest.raises(VehicleError, match=r"is a directory, not an arducopter binary"):
        resolve_binary(tmp_path, env={})


def test_explicit_binary_finds_copter_parm_in_its_source_tree(tmp_path: Path) -> None:
    tree = tmp_path / "ardupilot"
    binary = make_executable(tree / "build" / "sitl" / "bin" / "arducopter")
    assert resolve_binary(binary, env={}).defaults_parm_path is None
    parm = tree / "Tools" / "autotest" / "default_params" / "copter.parm"
    parm.parent.mkdir(parents=True)
    parm.write_bytes(fs.COPTER_PARM)
    assert resolve_binary(binary, env={}).defaults_parm_path == parm
    beside = tree / "build" / "sitl" / "bin" / "copter.parm"
    beside.write_bytes(fs.COPTER_PARM)
    assert resolve_binary(binary, env={}).defaults_parm_path == beside



def test_explicit_binary_version_comes_from_its_boot_banner(tmp_path: Path) -> None:
    # A source build has no git-version.txt; ArduCopter's banner string is in the binary (as in 4.7.0-dev SITL:
    # "ArduCopter V4.7.0-dev (2598e9d4)").
    binary = make_executable(tmp_path / "arducopter")
    binary.write_bytes(b"\x7fELF\0junk\0ArduCopter V4.7.0-dev\0x\0ArduCopter V4.7.0-dev (2598e9d4)\0tail")
    got = resolve_binary(binary, env={})
    assert (got.apm_version, got.git_sha) == ("ArduCopter V4.7.0-dev", "2598e9d4")
    assert got.describe() == f"ArduCopter V4.7.0-dev (custom {binary}, git 2598e9d4, sha256 {got.sha256[:12]})"
    plain = make_executable(tmp_path / "other")
    assert resolve_binary(plain, env={}).describe().startswith(f"custom arducopter {plain} (sha256 ")


# --- small pure pieces ----------------------------------------------------------------------------------------


@given(st.tuples(st.integers(0, 99), st.integers(0, 99), st.integers(0, 999)))
def test_pinned_versions_are_accepted(v: tuple[int, int, int]) -> None:
    name = "stable-{}.{}.{}".format(*v)
    assert check_version(name) == name


@pytest.mark.parametrize(
    "bad", ["", "Stable", "stable-4.6", "../stable", "stable/../../x", "4.6.3", "beta-4.6.3"]
)
def test_other_versions_are_a_flag_error(bad: str) -> None:
    with pytest.raises(MissionError, match="is not a SITL release"):
        check_version(bad)


def test_board_per_machine() -> None:
    assert sitl_board("x86_64", "linux") == sitl_board("AMD64", "linux") == BOARD_X86_64
    assert sitl_board("aarch64", "linux") == sitl_board("armv7l", "linux") == BOARD_ARMHF
    with pytest.raises(VehicleError, match=r"no SITL binary for this machine \('riscv64'\)"):
        sitl_board("riscv64", "linux")
    with pytest.raises(VehicleError, match=r"Linux only; this is 'darwin'") as exc:
        sitl_board("x86_64", "darwin")
    assert "./waf configure --board sitl" in exc.value.hint


def test_parse_git_version_and_params_ref() -> None:
    assert parse_git_version(fs.GIT_VERSION_TXT, "u") == (fs.GIT_SHA, "ArduCopter V4.6.3")
    assert (
        params_ref(None, "ArduCopter V4.5.7", "4.5.7-FIRMWARE_VERSION_TYPE_OFFICIAL", "u") == "Copter-4.5.7"
    )
    with pytest.raises(VehicleError, match=r"^http://x/git-version\.txt is not a git-version\.txt"):
        parse_git_version("<html></html>", "http://x/git-version.txt")


def test_cache_root_follows_xdg(tmp_path: Path) -> None:
    assert default_cache_root({"SWARMCTL_CACHE_DIR": str(tmp_path)}) == tmp_path
    assert default_cache_root({"XDG_CACHE_HOME": str(tmp_path)}) == tmp_path / "swarmctl"
    assert default_cache_root({"XDG_CACHE_HOME": "relative"}) == Path.home() / ".cache" / "swarmctl"
    assert default_cache_root({}) == Path.home() / ".cache" / "swarmctl"
