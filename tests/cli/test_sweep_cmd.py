"""`swarmctl sweep` end to end on a local Ray (2 tiny trainings, then a rerun that skips them), and
`swarmctl sweep-report` on a results file written here (mean ± std over seeds, failed trials, PNGs)."""

from __future__ import annotations

import json
import math

import pytest
from swarmctl_testing.sweeps import write_sweep
from typer.testing import CliRunner

from swarmctl.cli.app import app

runner = CliRunner()


def _line(trial, gamma, seed, success, status="ok", **extra):
    if status != "ok":
        return {"trial": trial, "status": status, "error": "boom"}
    return {"trial": trial, "status": "ok", "params": {"training.gamma": gamma}, "seed": seed,
            "metrics": {"success_rate": success, "time_to_formation_s": None, "final_rms_error_m": 1.0},
            "wall_s": 2.0, "node": {"id": "n1"}, **extra}


def test_sweep_report_tabulates_mean_and_std_over_seeds_and_draws_pngs(tmp_path):
    d = tmp_path / "runs" / "s"
    d.mkdir(parents=True)
    lines = [_line("a", 0.8, 0, 0.5), _line("b", 0.8, 1, 1.0), _line("c", 0.9, 0, 0.25), _line("d", 0.9, 1, "x",
                                                                                                 status="failed")]
    (d / "results.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n{torn")
    out_json = tmp_path / "r.json"
    r = runner.invoke(app, ["sweep-report", str(d), "--json", str(out_json)], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "3 trials, 1 failed" in r.output
    assert "0.75 ± 0.354" in r.output  # (0.5, 1.0): mean 0.75, sample std 0.3536
    rows = json.loads(out_json.read_text())
    g08 = next(x for x in rows if x["params"]["training.gamma"] == 0.8)
    assert g08["seeds"] == [0, 1] and math.isclose(g08["success_rate"]["std"], math.sqrt(0.125))
    g09 = next(x for x in rows if x["params"]["training.gamma"] == 0.9)
    assert g09["success_rate"] == {"mean": 0.25, "std": 0.0, "n": 1}
    png = d / "plots" / "success_rate_vs_training_gamma.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (d / "plots" / "time_to_formation_s_vs_training_gamma.png").exists()  # no value to plot


def test_sweep_report_counts_only_the_current_sweep_files_trials(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    lines = [_line("old", 0.8, 0, 0.0), _line("new", 0.8, 0, 1.0)]  # "old": an earlier version of the file
    (d / "results.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    (d / "trials.json").write_text(json.dumps([{"trial": "new", "params": {"training.gamma": 0.8}, "seed": 0}]))
    r = runner.invoke(app, ["sweep-report", str(d), "--no-plots"], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "1 trials" in r.output and "1 ± 0" in r.output


def test_sweep_report_without_results_exits_2(tmp_path):
    r = runner.invoke(app, ["sweep-report", str(tmp_path)])
    assert r.exit_code == 2 and "no results.jsonl" in r.output and "swarmctl sweep" in r.output


def test_sweep_runs_on_a_local_ray_and_a_rerun_skips_what_is_done(tmp_path):
    import ray

    path = write_sweep(tmp_path, name="cli", parameters={"training.gamma": {"grid": [0.8]}}, seeds=[0, 1])
    out = tmp_path / "out"
    r = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--num-cpus", "2"], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "2 of 2 trials to run" in r.output and "2 ran now" in r.output
    assert not ray.is_initialized()  # the local Ray it started is stopped
    lines = [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]
    assert sorted(x["seed"] for x in lines) == [0, 1] and all(x["status"] == "ok" for x in lines)
    r2 = runner.invoke(app, ["sweep", str(path), "--out", str(out)], env={"COLUMNS": "200"})
    assert r2.exit_code == 0, r2.output
    assert "all 2 trials already done" in r2.output and "0 ran now, 2 done before" in r2.output
    assert len((out / "results.jsonl").read_text().splitlines()) == 2


def test_help_names_both_commands():
    r = runner.invoke(app, ["--help"])
    assert "sweep" in r.output and "sweep-report" in r.output
    r = runner.invoke(app, ["sweep", "--help"], env={"COLUMNS": "200"})
    assert r.exit_code == 0 and "--address" in r.output and "results.jsonl" in r.output


def _ray_pids() -> set[int]:
    """Live Ray processes on this machine (raylet, gcs_server, workers), zombies left out."""
    from pathlib import Path

    out = set()
    for p in Path("/proc").iterdir():
        if not p.name.isdigit():
            continue
        try:
            cmd = (p / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            if "\nState:\tZ" in (p / "status").read_text():
                continue
        except OSError:
            continue
        if "ray::" in cmd or "/ray/core/src/ray/" in cmd or "ray/_private/" in cmd or "ray/dashboard/" in cmd:
            out.add(int(p.name))
    return out


@pytest.mark.slow
def test_ctrl_c_keeps_finished_trials_leaves_no_ray_and_the_rerun_finishes_the_rest(tmp_path):
    import signal
    import subprocess
    import sys
    import time

    path = write_sweep(tmp_path, name="sigint", parameters={"training.gamma": {"grid": [0.8, 0.85, 0.9]}},
                       seeds=[0, 1], train={"eval_episodes": 5, "episodes": 10})
    out = tmp_path / "out"
    before = _ray_pids()
    proc = subprocess.Popen([sys.executable, "-m", "swarmctl", "sweep", str(path), "--out", str(out), "--num-cpus",
                             "2"], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        results = out / "results.jsonl"
        end = time.monotonic() + 120
        while time.monotonic() < end and not (results.exists() and results.read_text().strip()):
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        text = proc.communicate(timeout=120)[0].decode(errors="replace")
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, text
    assert "interrupted" in text and "run the same command again" in text
    done = [json.loads(x) for x in results.read_text().splitlines()]
    assert 1 <= len(done) < 6 and all(x["status"] == "ok" for x in done)
    end = time.monotonic() + 15
    while time.monotonic() < end and _ray_pids() - before:
        time.sleep(0.5)
    assert not _ray_pids() - before, "the sweep's Ray outlived it"
    r = runner.invoke(app, ["sweep", str(path), "--out", str(out), "--num-cpus", "2"], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert f"{6 - len(done)} ran now, {len(done)} done before" in r.output
    ids = [json.loads(x)["trial"] for x in results.read_text().splitlines()]
    assert len(ids) == 6 == len(set(ids))


def test_an_address_where_no_ray_listens_exits_2_at_once(tmp_path):
    import socket

    import ray

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # closed again below: nothing listens there
    r = runner.invoke(app, ["sweep", str(write_sweep(tmp_path)), "--out", str(tmp_path / "o"), "--address",
                            f"127.0.0.1:{port}"])
    assert r.exit_code == 2 and f"--address 127.0.0.1:{port}: no Ray head answers there" in r.output, r.output
    assert not ray.is_initialized()


def test_sweep_report_plots_a_category_such_as_a_variant_or_a_target_set(tmp_path):
    d = tmp_path / "s"
    d.mkdir()
    sets = [[[0.0, -5.0], [-4.33, 2.5], [4.33, 2.5]], [[1.0, 1.0], [2.0, 2.0], [3.0, 3.0]]]
    lines = [{**_line(f"t{i}", 0.8, i % 2, 0.5 * (i % 2)), "params": {"variant": f"v{i // 2}",
                                                                    "formation.targets_m": sets[i // 2]}}
             for i in range(4)]
    (d / "results.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    r = runner.invoke(app, ["sweep-report", str(d)], env={"COLUMNS": "200"})
    assert r.exit_code == 0, r.output
    assert "0.25 ± 0.354" in r.output
    for name in ("success_rate_vs_variant.png", "success_rate_vs_formation_targets_m.png"):
        assert (d / "plots" / name).read_bytes()[:4] == b"\x89PNG"
