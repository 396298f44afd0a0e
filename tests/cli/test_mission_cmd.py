"""`swarmctl mission ...` through Typer's runner, and the installed console script as a real process."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.mission import mission_from_dict

ROOT = Path(__file__).resolve().parents[2]
TRIANGLE = ROOT / "missions" / "triangle.yaml"
runner = CliRunner()


def test_validate_prints_summary() -> None:
    r = runner.invoke(app, ["mission", "validate", str(TRIANGLE)])
    assert r.exit_code == 0, r.output
    assert r.output.startswith("ok  triangle: 3 drones, targets (0, -5), (-4.33, 2.5), (4.33, 2.5)")


def test_validate_bad_file_exit_2_without_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(
        "name: bad\naltitude_m: -1\ndrones:\n  - start_m: [0, 0]\n  - start_m: [0, oops]\n"
        "formation: {targets_m: [[0, 1], [2, 2]]}\ncolour: red\n"
    )
    r = runner.invoke(app, ["mission", "validate", str(bad)])
    assert r.exit_code == 2
    assert "3 invalid fields" in r.stderr
    for path in ("altitude_m:", "drones[1].start_m[1]:", "colour: unknown field"):
        assert path in r.stderr
    assert "Traceback" not in r.output + r.stderr
    assert "hint:" in r.stderr


def test_show_includes_defaults_and_round_trips() -> None:
    r = runner.invoke(app, ["mission", "show", str(TRIANGLE)])
    assert r.exit_code == 0
    data = yaml.safe_load(r.stdout)
    assert data["training"]["buffer_size"] == 15000
    assert mission_from_dict(data).name == "triangle"
    assert "uav_1: [-4.330, 2.500]" in r.stdout


def test_schema_is_json_with_descriptions() -> None:
    r = runner.invoke(app, ["mission", "schema"])
    schema = json.loads(r.stdout)
    assert schema["additionalProperties"] is False
    assert "mission frame" in schema["$defs"]["DroneSpec"]["properties"]["start_m"]["description"]


@pytest.mark.parametrize(("shape", "n"), [("triangle", 3), ("circle", 5), ("line", 4), ("grid", 6)])
def test_new_template_validates(tmp_path: Path, shape: str, n: int) -> None:
    r = runner.invoke(app, ["mission", "new", "--shape", shape, "-n", str(n)])
    assert r.exit_code == 0, r.output
    assert r.stdout.startswith("# swarmctl mission")
    p = tmp_path / "m.yaml"
    p.write_text(r.stdout)
    assert runner.invoke(app, ["mission", "validate", str(p)]).exit_code == 0


def test_new_rejects_bad_shape() -> None:
    r = runner.invoke(app, ["mission", "new", "--shape", "star"], env={"COLUMNS": "200"})
    assert r.exit_code == 2
    assert "'star' is not one of 'triangle', 'line', 'circle', 'grid'" in r.stderr
    r = runner.invoke(app, ["mission", "new", "--shape", "cirlce"], env={"COLUMNS": "200"})
    assert r.exit_code == 2 and "did you mean `circle`?" in r.stderr


def installed_script() -> str:
    exe = Path(sys.executable).with_name("swarmctl")
    return str(exe) if exe.exists() else (shutil.which("swarmctl") or pytest.skip("swarmctl script not installed"))


def test_installed_script_as_a_process(tmp_path: Path) -> None:
    exe = installed_script()
    out = subprocess.run([exe, "--help"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and "mission" in out.stdout
    out = subprocess.run([exe, "mission", "validate", str(TRIANGLE)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("ok  triangle")
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: [unclosed\n")
    out = subprocess.run([exe, "mission", "validate", str(bad)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 2
    assert "invalid YAML at line" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run([sys.executable, "-m", "swarmctl", "--version"], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.startswith("swarmctl ")
