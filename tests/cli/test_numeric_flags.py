"""Non-finite and absurd numbers are plain errors (exit 2, no traceback): in mission files through the CLI, and in
every numeric flag of every command (issue #11)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import pytest
import typer.main
from typer.testing import CliRunner

from swarmctl.cli.app import app
from swarmctl.cli.options import check_number
from swarmctl.errors import MissionError

ROOT = Path(__file__).resolve().parents[2]
TRIANGLE = ROOT / "missions" / "triangle.yaml"
runner = CliRunner()


def test_mission_validate_refuses_nonfinite_numbers_with_their_paths(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text(TRIANGLE.read_text()
                   .replace("altitude_m: 5.0", "altitude_m: .inf")
                   .replace("[-4.33, 2.5]", "[.nan, 2.5]")
                   .replace("\nsafety:\n", "\nsafety:\n  hold_grace_s: -.inf\n"))  # the triangle's own section
    r = runner.invoke(app, ["mission", "validate", str(bad)])
    assert r.exit_code == 2, r.output
    assert f"error: {bad}: 3 invalid fields" in r.stderr
    for line in ("altitude_m: Input should be a finite number, got .inf",
                 "formation.targets_m[1][0]: Input should be a finite number, got .nan",
                 "safety.hold_grace_s: Input should be a finite number, got -.inf"):
        assert line in r.stderr
    assert "hint:" in r.stderr and "Traceback" not in r.output + r.stderr


def test_mission_validate_refuses_a_duplicate_key(tmp_path: Path) -> None:
    dup = tmp_path / "dup.yaml"
    dup.write_text(TRIANGLE.read_text() + "altitude_m: 6.0\n")
    r = runner.invoke(app, ["mission", "validate", str(dup)])
    assert r.exit_code == 2 and "duplicate key 'altitude_m' (first given at line 6)" in r.stderr


def test_mission_validate_deep_nesting_as_a_process(tmp_path: Path) -> None:
    # A real process, as the hostile tester ran it: it used to end in a RecursionError traceback.
    deep = tmp_path / "deep.yaml"
    deep.write_text("name: " + "[" * 100_000 + "]" * 100_000 + "\n")
    p = subprocess.run([sys.executable, "-m", "swarmctl", "mission", "validate", str(deep)],
                       capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 2, p.stderr
    assert "nested deeper than" in p.stderr and "Traceback" not in p.stderr


def test_sim_refuses_a_nonfinite_control_period_instead_of_printing_nan(tmp_path: Path) -> None:
    for field in ("control_period_s: 0.3", "altitude_m: 5.0"):
        bad = tmp_path / "bad.yaml"
        bad.write_text(TRIANGLE.read_text().replace(field, field.split(":")[0] + ": .inf"))
        r = runner.invoke(app, ["sim", str(bad)])
        assert r.exit_code == 2 and "nan" not in r.output.lower(), r.output
        assert f"{field.split(':')[0]}: Input should be a finite number" in r.stderr


def _numeric_flags() -> list[tuple[list[str], list[str], type]]:
    """(command path, the option's names, int or float) for every numeric option of every command."""
    out: list[tuple[list[str], list[str], type]] = []

    def walk(cmd: object, path: list[str]) -> None:
        subs = getattr(cmd, "commands", None)
        if subs is not None:
            for name, sub in subs.items():
                walk(sub, [*path, name])
            return
        for p in cmd.params:  # type: ignore[attr-defined]
            ann = p.type_descriptor.annotation
            kind = next((t for t in (int, float) if ann is t or ann == t | None), None)
            if kind is not None and p.param_type_name == "option":
                out.append((path, list(p.opts), kind))

    walk(typer.main.get_command(app), [])
    return out


FLAGS = _numeric_flags()


def _required_args(path: list[str]) -> list[str]:
    """Values for a command's required arguments: the triangle for a mission or log file, hold for a command."""
    if path == ["mqtt-command"]:
        return ["tri", "hold"]
    if path == ["agent"]:
        return [str(TRIANGLE), "--drone-id", "0", "--connect", "udpin://127.0.0.1:9"]
    if path in (["sim"], ["train"], ["eval"], ["sitl-up"], ["sitl-identify"], ["fly"], ["mission", "validate"]):
        return [str(TRIANGLE)]
    return []


def test_the_walk_finds_the_numeric_flags() -> None:
    names = {(" ".join(p), o[-1]) for p, o, _ in FLAGS}
    for expected in (("sitl-up", "--speedup"), ("fly", "--max-steps"), ("fly", "--hold-s"), ("sim", "--threshold-m"),
                     ("sitl-identify", "--step-s"), ("monitor", "--duration-s"), ("mission new", "--size-m")):
        assert expected in names
    assert len(FLAGS) >= 28


@pytest.mark.parametrize(("path", "opts", "kind"), FLAGS, ids=[f"{' '.join(p)} {o[-1]}" for p, o, _ in FLAGS])
def test_every_numeric_flag_refuses_nonfinite_and_absurd_values(path: list[str], opts: list[str], kind: type) -> None:
    values = ["nan", "-inf", "1e300"] if kind is float else ["1" + "0" * 30, "-" + "1" + "0" * 30]
    for value in values:
        r = runner.invoke(app, [*path, *_required_args(path), opts[-1], value])
        text = r.output + (r.stderr or "")
        assert r.exit_code == 2, (path, opts, value, text)
        ours = any(f"{o} must be" in text for o in opts) and "hint: give" in text
        typers = any(f"Invalid value for '{o}'" in text for o in opts)  # an option's own min=, a usage error
        assert ours or typers, (path, opts, value, text)
        assert "Traceback" not in text and isinstance(r.exception, SystemExit), text


def test_check_number_names_the_flag_and_the_range() -> None:
    check_number("--hold-s", 0.0, ge=0, le=10)
    check_number("--seed", None, ge=0, le=10)  # an unset flag passes
    for value, problem in ((math.nan, "--hold-s must be a finite number, got nan"), (-1.0, "--hold-s must be >= 0"),
                           (11.0, "--hold-s must be <= 10, got 11")):
        with pytest.raises(MissionError, match=problem) as ei:
            check_number("--hold-s", value, ge=0, le=10)
        assert ei.value.hint == "give --hold-s a number with 0 <= x <= 10"
    with pytest.raises(MissionError, match=r"--speedup must be > 0, got 0"):
        check_number("--speedup", 0, gt=0, le=100)
