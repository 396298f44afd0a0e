"""Sweeps on a local Ray (one per module, 2 CPUs): a 4-trial training sweep through the library core, resume
after a stopped sweep with no trial run twice, and 2 SITL-eval trials in parallel, each on its own surrogate
fleet with its own ports, every process gone at the end."""

from __future__ import annotations

import json
import os

import pytest
from swarmctl_testing.sweeps import write_sweep

from swarmctl.errors import Interrupted
from swarmctl.sweep.run import TrialDone, read_results, run_sweep
from swarmctl.sweep.spec import load_sweep

pytestmark = pytest.mark.usefixtures("local_ray")


def _ok(out):
    return [r for r in read_results(out / "results.jsonl") if r["status"] == "ok"]


def test_four_trial_sweep_writes_every_trial_and_a_rerun_skips_them(tmp_path):
    s = load_sweep(write_sweep(tmp_path, tensorboard=True))
    out = tmp_path / "runs" / s.name
    res = run_sweep(s, out)
    assert len(res.ran) == 4 and not res.failed and res.skipped == 0
    lines = _ok(out)
    assert sorted(r["trial"] for r in lines) == sorted(t.trial_id for t in s.trials)
    for r in lines:
        assert set(r["params"]) == {"training.gamma"} and r["seed"] in (0, 1)
        assert 0.0 <= r["metrics"]["success_rate"] <= 1.0 and r["metrics"]["train_episodes"] > 0
        assert r["wall_s"] > 0 and r["node"]["id"]
        assert r["torch_threads"] == 1  # one torch thread per 1-CPU trial (setup_torch; Ray also sets OMP_NUM_THREADS)
        d = out / r["trial"]
        assert (d / "final.pt").exists() and (d / "eval.json").exists()
        assert json.loads((d / "eval.json").read_text())["episodes"] == 5  # the sweep's train.eval_episodes
        trained = (d / "mission.yaml").read_text()
        assert f"gamma: {r['params']['training.gamma']}" in trained and f"seed: {r['seed']}" in trained
        assert list((out / "tensorboard" / r["trial"]).glob("events.out.tfevents.*"))  # every trial logged
    again = run_sweep(s, out)
    assert again.ran == [] and again.skipped == 4
    assert len(read_results(out / "results.jsonl")) == 4


def test_a_stopped_sweep_resumes_without_running_a_finished_trial_again(tmp_path):
    s = load_sweep(write_sweep(tmp_path, name="resume"))
    out = tmp_path / "runs" / s.name
    seen: list[str] = []

    def on_event(e):
        if isinstance(e, TrialDone):
            seen.append(e.record["trial"])

    with pytest.raises(Interrupted) as ei:
        run_sweep(s, out, on_event=on_event, should_stop=lambda: bool(seen))  # "Ctrl-C" after the first
    assert "run the same command again" in (ei.value.hint or "")
    first = _ok(out)
    assert 1 <= len(first) < 4 and sorted(r["trial"] for r in first) == sorted(seen)
    stamps = {r["trial"]: (out / r["trial"] / "final.pt").stat().st_mtime_ns for r in first}
    res = run_sweep(s, out)
    assert {r["trial"] for r in res.ran}.isdisjoint(stamps)  # none of the finished ones ran again
    assert len(res.ran) == 4 - len(first) and res.skipped == len(first)
    for tid, ns in stamps.items():
        assert (out / tid / "final.pt").stat().st_mtime_ns == ns  # their files untouched
    ids = [r["trial"] for r in _ok(out)]
    assert sorted(ids) == sorted(t.trial_id for t in s.trials) and len(ids) == len(set(ids))


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


def _sitl_sweep(tmp_path, seeds):
    import yaml
    from swarmctl_testing.sweeps import TINY

    raw = yaml.safe_load(TINY.read_text())
    raw["name"] = "fleet"
    raw["safety"] = {"telemetry_timeout_s": 4.0, "hold_grace_s": 3.0}
    raw["training"]["success_hold_s"] = 0.0
    mp = tmp_path / "fleet.yaml"
    mp.write_text(yaml.safe_dump(raw))
    s = load_sweep(write_sweep(tmp_path, name="sitl", mission=str(mp), run="eval", parameters={}, seeds=seeds,
                               eval={"policy": "greedy", "backend": "sitl", "episodes": 1, "steps": 20,
                                     "speedup": 8.0}, metrics=["success_rate", "sim_gap_rms_m"]))
    assert s.cpus_per_trial == 1.0  # surrogate copters: 1 CPU a trial, so 2 run at once on 2 CPUs
    out = tmp_path / "runs" / s.name
    res = run_sweep(s, out)
    assert not res.failed, res.failed
    lines = sorted(_ok(out), key=lambda r: r["started_at"])
    assert len(lines) == len(seeds)
    for r in lines:
        assert r["metrics"]["success_rate"] is not None and r["metrics"]["sim_gap_rms_m"] is not None
        assert r["swarm"]["surrogate_copters"] is True
        assert not [p for p in r["swarm"]["pids"] if _alive(p)]  # every copter stopped
        assert not (out / r["trial"] / "sitl" / "state.json").exists()
    for i, a in enumerate(lines):  # trials that overlapped in time used disjoint ports
        for b in lines[i + 1:]:
            if b["started_at"] < a["started_at"] + a["wall_s"]:
                pa = set(a["swarm"]["flight_ports"]) | set(a["swarm"]["status_ports"])
                pb = set(b["swarm"]["flight_ports"]) | set(b["swarm"]["status_ports"])
                assert len(pa) == len(pb) == 6 and pa.isdisjoint(pb)
    return lines


def _max_concurrent(lines) -> int:
    edges = sorted([(r["started_at"], 1) for r in lines] + [(r["started_at"] + r["wall_s"], -1) for r in lines],
                   key=lambda e: (e[0], e[1]))
    cur = best = 0
    for _, d in edges:
        cur += d
        best = max(best, cur)
    return best


def test_two_sitl_eval_trials_fly_in_parallel_on_their_own_ports_and_leave_no_process(tmp_path):
    lines = _sitl_sweep(tmp_path, [0, 1])
    assert _max_concurrent(lines) == 2  # they overlapped: 2 at a time


@pytest.mark.slow
def test_four_sitl_eval_trials_run_two_at_a_time(tmp_path):
    lines = _sitl_sweep(tmp_path, [0, 1, 2, 3])
    assert _max_concurrent(lines) == 2  # 2 CPUs, 1 per trial: never more than 2 swarms at once
