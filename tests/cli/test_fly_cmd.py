"""``swarmctl fly`` and ``swarmctl plot``: help, and the user errors that stop before anything is armed."""

from __future__ import annotations

import socket
from pathlib import Path

import yaml
from swarmctl_testing.policy_files import all_nan_checkpoint, all_nan_npz, wrong_inner_shape_npz
from typer.testing import CliRunner

from swarmctl.cli.app import app

REPO = Path(__file__).resolve().parents[2]
runner = CliRunner()


def mission_with(tmp_path: Path, connect: list[str | None]) -> Path:
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    for d, url in zip(raw["drones"], connect, strict=True):
        if url is not None:
            d["connect"] = url
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump(raw))
    return p


def test_fly_help_lists_options_and_exit_codes():
    res = runner.invoke(app, ["fly", "--help"])
    assert res.exit_code == 0
    text = " ".join(res.output.replace("│", " ").split())  # the help wraps at the terminal's width
    for word in ("--policy", "--checkpoint", "--dry-run", "--yes", "--hold-s", "--end", "--run-dir", "4 a safety",
                 "3 vehicle/preflight problem, or a drone not confirmed landed"):
        assert word in text


def test_fly_needs_exactly_one_policy(tmp_path):
    res = runner.invoke(app, ["fly", str(REPO / "missions" / "triangle.yaml"), "--run-dir", str(tmp_path)])
    assert res.exit_code == 2
    assert "no policy given" in res.output
    res = runner.invoke(app, ["fly", str(REPO / "missions" / "triangle.yaml"), "--policy", "greedy", "--checkpoint",
                              str(tmp_path), "--run-dir", str(tmp_path)])
    assert res.exit_code == 2 and "give one of --policy or --checkpoint, not both" in res.output


def test_fly_missing_policy_file(tmp_path):
    res = runner.invoke(app, ["fly", str(REPO / "missions" / "triangle.yaml"), "--policy", str(tmp_path / "x.npz"),
                              "--run-dir", str(tmp_path)])
    assert res.exit_code == 2
    assert "x.npz" in res.output


def test_fly_without_a_fleet_or_urls_says_how_to_get_one(tmp_path):
    # #15 problem 2: the same mistake as `sitl-status` without a swarm, so the same exit code (3), not 2.
    mission = REPO / "missions" / "triangle.yaml"
    res = runner.invoke(app, ["fly", str(mission), "--policy", "greedy", "--run-dir", str(tmp_path / "nothing")])
    assert res.exit_code == 3
    assert f"no SITL swarm is running in {tmp_path / 'nothing'} (--run-dir" in res.output
    assert "drones[0].connect is not set" in res.output
    assert f"`swarmctl sitl-up {mission} --surrogate --detach --run-dir {tmp_path / 'nothing'}`" in res.output
    assert "Traceback" not in res.output


def test_fly_bad_connection_url_is_a_clear_vehicle_error(tmp_path):
    m = mission_with(tmp_path, ["nope://127.0.0.1:9", None, None])
    res = runner.invoke(app, ["fly", str(m), "--policy", "greedy", "--run-dir", str(tmp_path / "none")])
    assert res.exit_code == 2  # drones[1] has no URL: refused before any connection
    m = mission_with(tmp_path, ["nope://127.0.0.1:9", "udpin://127.0.0.1:1", "udpin://127.0.0.1:2"])
    res = runner.invoke(app, ["fly", str(m), "--policy", "greedy", "--run-dir", str(tmp_path / "none"), "--yes"])
    assert res.exit_code == 3, res.output
    assert "uav_0: cannot open connection 'nope://127.0.0.1:9'" in res.output
    assert "Traceback" not in res.output


def test_fly_silent_vehicle_times_out_with_drone_and_url(tmp_path):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    url = f"udpin://127.0.0.1:{port}"
    m = mission_with(tmp_path, [url, "udpin://127.0.0.1:1", "udpin://127.0.0.1:2"])
    res = runner.invoke(app, ["fly", str(m), "--policy", "greedy", "--run-dir", str(tmp_path / "none"),
                              "--connect-timeout-s", "1", "--yes"])
    assert res.exit_code == 3
    assert f"uav_0: no heartbeat from an autopilot on {url} within 1 s" in res.output


def test_fly_rejects_bad_flags(tmp_path):
    res = runner.invoke(app, ["fly", str(REPO / "missions" / "triangle.yaml"), "--policy", "greedy", "--hold-s", "-1"])
    assert res.exit_code == 2 and "--hold-s must be >= 0" in res.output
    res = runner.invoke(app, ["fly", str(REPO / "missions" / "triangle.yaml"), "--policy", "greedy", "--end", "crash"])
    assert res.exit_code == 2


def test_plot_missing_and_bad_logs(tmp_path):
    res = runner.invoke(app, ["plot", str(tmp_path / "none.jsonl")])
    assert res.exit_code == 2 and "does not exist" in res.output
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"type": "step"}\n')
    res = runner.invoke(app, ["plot", str(bad)])
    assert res.exit_code == 2 and "has no header line" in res.output


def test_flight_path_never_imports_torch():
    import json
    import subprocess
    import sys

    code = ("import json, sys; import swarmctl.cli.fly_cmd, swarmctl.fly.runtime, swarmctl.vehicles.live, "
            "swarmctl.vehicles.mavsdk_link, swarmctl.fly.policy; print(json.dumps(sorted(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True)
    assert "torch" not in {m.split(".")[0] for m in json.loads(out.stdout)}


def _no_fleet_dry_run(tmp_path, spec):
    return runner.invoke(app, ["fly", str(REPO / "missions" / "triangle.yaml"), "--policy", str(spec), "--dry-run",
                               "--run-dir", str(tmp_path / "nothing")])


def test_fly_dry_run_refuses_a_wrong_inner_shape_npz_exit_2_naming_the_key(tmp_path):
    res = _no_fleet_dry_run(tmp_path, wrong_inner_shape_npz(tmp_path / "inner.npz"))
    assert res.exit_code == 2, res.output
    assert "inner.npz: 'w1' has shape (3, 48, 32)" in res.output and "hint:" in res.output
    # refused at load, before looking for a swarm (there is none here: that error would come next)
    assert "no SITL swarm is running" not in res.output and "Traceback" not in res.output


def test_fly_dry_run_refuses_an_all_nan_checkpoint_exit_2(tmp_path):
    from swarmctl.mission import load_mission

    nan_pt = all_nan_checkpoint(load_mission(REPO / "missions" / "triangle.yaml"), tmp_path / "nan.pt")
    res = _no_fleet_dry_run(tmp_path, nan_pt)
    assert res.exit_code == 2, res.output
    assert "nan.pt: 'learner.actor_params' holds" in res.output and "non-finite" in res.output
    assert "no SITL swarm is running" not in res.output and "Traceback" not in res.output
    res = _no_fleet_dry_run(tmp_path, all_nan_npz(tmp_path / "nan.npz"))
    assert res.exit_code == 2 and "nan.npz: 'w0' holds" in res.output, res.output


def test_a_failed_distance_to_start_names_the_flags_that_fix_it():
    # #15 problem 3: the hint said "fix the vehicles or parameters" to drones that had only landed elsewhere.
    from swarmctl.cli.fly_cmd import _preflight_hint
    from swarmctl.fly.runtime import DISTANCE_TO_START, CheckRow, Preflight

    mission = Path("m.yaml")
    away = Preflight([CheckRow("uav_0", DISTANCE_TO_START, "7.11 m (max 2)", "fail"),
                      CheckRow("uav_1", DISTANCE_TO_START, "0.10 m (max 2)", "ok")], [])
    hint = _preflight_hint(away, mission, "greedy", None, Path("/r"), False, 2.0)
    assert "`swarmctl fly m.yaml --policy greedy --run-dir /r --return-to-start`" in hint
    assert "`swarmctl fly m.yaml --policy greedy --run-dir /r --start-tolerance-m 8`" in hint and "--end rtl" in hint
    assert "uav_0 is not at its mission start" in hint and "uav_1" not in hint
    # Flying back was on: the drone is outside the geofence, which no flag fixes.
    outside = Preflight([CheckRow("uav_0", DISTANCE_TO_START, "12.00 m, outside the geofence: cannot fly back",
                                  "fail")], [])
    hint = _preflight_hint(outside, mission, None, Path("c.pt"), None, True, 2.0)
    assert "uav_0: outside the geofence" in hint and "--return-to-start`" not in hint
    other = Preflight([CheckRow("uav_2", "GPS fix", "NO_FIX (0 sats)", "fail")], [])
    assert _preflight_hint(other, mission, None, Path("c.pt"), None, True, 2.0) == (
        "fix the vehicles or parameters (see docs/flying.md), then re-check with "
        "`swarmctl fly m.yaml --checkpoint c.pt --dry-run`")


def test_fly_of_a_policy_from_another_mission_prints_the_fingerprint_note(tmp_path):
    """Issue #15, problem 6: `eval` noted a policy trained on another mission (a .pt), `fly` of its .npz said
    nothing. The note comes before any connection, as eval's does."""
    raw = yaml.safe_load((REPO / "missions" / "triangle.yaml").read_text())
    raw["name"], raw["formation"] = "other", {"targets_m": [[0.0, -6.0], [-5.0, 3.0], [5.0, 3.0]]}
    raw["observation_last_command"] = False  # the fixture policy's layout (the paper's)
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(raw))
    policy = REPO / "tests" / "fly" / "data" / "triangle_policy.npz"
    res = runner.invoke(app, ["fly", str(other), "--policy", str(policy), "--run-dir", str(tmp_path / "none")],
                        env={"COLUMNS": "300"})
    assert res.exit_code == 3  # no fleet (one exit code for 'no swarm'): refused after the policy was read
    text = " ".join(res.output.split())
    assert "note: policy trained on mission 'triangle' (fingerprint" in text and "this is 'other'" in text
    e = runner.invoke(app, ["eval", str(other), "--policy", str(policy), "--episodes", "1", "--plot",
                            str(tmp_path / "e.png")], env={"COLUMNS": "300"})
    assert e.exit_code == 0, e.output
    assert "note: policy trained on mission 'triangle' (fingerprint" in " ".join(e.output.split())
