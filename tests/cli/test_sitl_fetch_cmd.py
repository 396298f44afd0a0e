"""`swarmctl sitl-fetch` through Typer's runner, against a local HTTP server on 127.0.0.1 (never the internet)."""

from __future__ import annotations

import importlib.util
import socket
from pathlib import Path

import pytest
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.sitl.binaries import sitl_board

_spec = importlib.util.spec_from_file_location(
    "firmware_server", Path(__file__).resolve().parents[1] / "sitl" / "firmware_server.py"
)
assert _spec is not None and _spec.loader is not None
fs = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fs)

runner = CliRunner()
BOARD = sitl_board()  # the CLI fetches this machine's build


@pytest.fixture(autouse=True)
def _clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("http_proxy", "https_proxy", "all_proxy", "HTTP_PROXY", "HTTPS_PROXY", "ALL_PROXY"):
        monkeypatch.delenv(name, raising=False)
    for name in ("SWARMCTL_SITL_BINARY", "SWARMCTL_SITL_BASE_URL", "SWARMCTL_SITL_PARAMS_BASE_URL"):
        monkeypatch.delenv(name, raising=False)


@pytest.fixture
def server():
    with fs.FirmwareServer() as srv:
        srv.publish(board=BOARD, binary=fs.fake_elf(BOARD))
        yield srv


def fetch_args(srv, cache: Path, *extra: str) -> list[str]:
    return [
        "sitl-fetch",
        "--base-url",
        srv.base_url,
        "--params-base-url",
        srv.params_base_url,
        "--cache-dir",
        str(cache),
        "--timeout-s",
        "5",
        *extra,
    ]


def assert_one_clear_error(r, *texts: str) -> None:
    assert r.exit_code == 3, r.output
    assert r.stderr.startswith("error: ")
    assert r.stderr.count("error: ") == 1 and r.stderr.count("hint: ") == 1
    assert "Traceback" not in r.output + r.stderr
    for text in texts:
        assert text in r.stderr, r.stderr


def test_fetch_then_cached(server, tmp_path: Path) -> None:
    r = runner.invoke(app, fetch_args(server, tmp_path))
    assert r.exit_code == 0, r.stderr
    assert r.stdout.startswith("ok  ArduCopter V4.6.3 (stable, git 3fc7011a): downloaded\n")
    binary = tmp_path / "sitl" / "stable" / BOARD / "arducopter"
    assert f"  binary:   {binary}\n" in r.stdout
    assert f"  defaults: {binary.with_name('copter.parm')}\n" in r.stdout
    n = len(server.requests)
    r = runner.invoke(app, fetch_args(server, tmp_path))
    assert r.exit_code == 0, r.stderr
    assert "cached, checksums verified" in r.stdout
    assert len(server.requests) == n


def test_force_downloads_again(server, tmp_path: Path) -> None:
    assert runner.invoke(app, fetch_args(server, tmp_path)).exit_code == 0
    r = runner.invoke(app, fetch_args(server, tmp_path, "--force"))
    assert r.exit_code == 0, r.stderr
    assert ": downloaded" in r.stdout


def test_env_base_url_and_cache_dir(server, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("SWARMCTL_SITL_BASE_URL", server.base_url)
    monkeypatch.setenv("SWARMCTL_SITL_PARAMS_BASE_URL", server.params_base_url)
    monkeypatch.setenv("SWARMCTL_CACHE_DIR", str(tmp_path / "envcache"))
    r = runner.invoke(app, ["sitl-fetch"])
    assert r.exit_code == 0, r.stderr
    assert str(tmp_path / "envcache" / "sitl" / "stable" / BOARD / "arducopter") in r.stdout


def test_404_exit_3_names_the_url(server, tmp_path: Path) -> None:
    r = runner.invoke(app, fetch_args(server, tmp_path, "--version", "stable-9.9.9"))
    url = f"{server.base_url}/Copter/stable-9.9.9/{BOARD}/git-version.txt"
    assert_one_clear_error(r, f"error: {url} does not exist (HTTP 404 Not Found)", "--binary", "./waf copter")


def test_offline_exit_3(tmp_path: Path) -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    args = [
        "sitl-fetch",
        "--base-url",
        f"http://127.0.0.1:{port}",
        "--params-base-url",
        f"http://127.0.0.1:{port}",
    ]
    r = runner.invoke(app, [*args, "--cache-dir", str(tmp_path)])
    assert_one_clear_error(r, f"cannot reach 127.0.0.1:{port}", "connection refused", "--binary", "git clone")


def test_mid_file_death_exit_3(server, tmp_path: Path) -> None:
    server.die_mid_file.add(f"{server.folder(board=BOARD)}/arducopter")
    r = runner.invoke(app, fetch_args(server, tmp_path))
    assert_one_clear_error(r, "was cut off: the server sent", "nothing partial was cached")
    assert not (tmp_path / "sitl" / "stable" / BOARD).exists()


def test_tampered_cache_exit_3_with_force_hint(server, tmp_path: Path) -> None:
    assert runner.invoke(app, fetch_args(server, tmp_path)).exit_code == 0
    binary = tmp_path / "sitl" / "stable" / BOARD / "arducopter"
    binary.write_bytes(binary.read_bytes() + b"\x00")
    r = runner.invoke(app, fetch_args(server, tmp_path))
    assert_one_clear_error(
        r, "changed after it was downloaded", "swarmctl sitl-fetch --version stable --force"
    )


def test_corrupt_download_exit_3(server, tmp_path: Path) -> None:
    server.files[f"{server.folder(board=BOARD)}/arducopter"] = b"<html>503 Service Unavailable</html>"
    r = runner.invoke(app, fetch_args(server, tmp_path))
    assert_one_clear_error(r, "is not an ELF executable")


def test_bad_version_is_a_flag_error(tmp_path: Path) -> None:
    r = runner.invoke(app, ["sitl-fetch", "--version", "stabel", "--cache-dir", str(tmp_path)])
    assert r.exit_code == 2
    assert "--version 'stabel' is not a SITL release" in r.stderr


def test_help() -> None:
    r = runner.invoke(app, ["sitl-fetch", "--help"])
    assert r.exit_code == 0
    for flag in ("--version", "--base-url", "--params-base-url", "--cache-dir", "--force"):
        assert flag in r.stdout


def test_rich_progress_bar_draws_each_file(server, tmp_path: Path) -> None:
    import io

    from rich.console import Console

    from swarmctl.cli.sitl_fetch_cmd import RichDownloadProgress
    from swarmctl.sitl.binaries import fetch_binary

    out = io.StringIO()
    console = Console(file=out, force_terminal=True, width=120)
    with RichDownloadProgress(console) as progress:
        fetch_binary(
            base_url=server.base_url,
            params_base_url=server.params_base_url,
            cache_dir=tmp_path,
            progress=progress,
            env={},
        )
    drawn = out.getvalue()
    for label in ("git-version.txt", "firmware-version.txt", "arducopter stable", "copter.parm"):
        assert label in drawn
    assert "200.0/200.0 kB" in drawn  # the fake binary's size, as rich's DownloadColumn writes it
