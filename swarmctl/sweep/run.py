"""Run a sweep's trials on Ray (core tasks, not Tune: docs/sweeps.md says why) into ``SWEEP_DIR``.

``SWEEP_DIR`` (``runs/NAME`` by default)::

    sweep.yaml        the sweep file as given
    trials.json       its trials (id, params, seed): what sweep-report counts
    results.jsonl     one line per finished trial: params, seed, metrics, wall time, node (failures too)
    TRIAL/            each trial's run directory (train_mission's files, or eval.json and sitl/)
    tensorboard/TRIAL the trial's TensorBoard events (``tensorboard: true``)

Every trial is one Ray task reserving ``Sweep.cpus_per_trial`` CPUs (1 for a training), so Ray runs as many at a
time as the cluster has CPUs. The driver writes each result line the moment its task returns (flushed and
fsynced), so a killed sweep loses no finished trial, and a rerun skips every trial with an ``ok`` line.
``should_stop`` (the CLI's Ctrl-C) cancels the trials not yet finished (a running one gets a
``KeyboardInterrupt``: a training stops, a live swarm lands and its processes are stopped) and raises
``Interrupted``.

Nothing here prints: progress goes to ``on_event`` as ``SweepStarted`` / ``TrialDone`` / ``TrialFailed``.
"""

from __future__ import annotations

import json
import os
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from swarmctl.errors import Interrupted, MissionError, SwarmctlError
from swarmctl.sweep.spec import Sweep
from swarmctl.sweep.trial import TrialTask, run_trial

RESULTS = "results.jsonl"
CANCEL_GRACE_S = 60.0
"""After Ctrl-C, how long the driver waits for cancelled trials to land their swarms and stop."""


@dataclass(frozen=True)
class SweepStarted:
    """Ray is up and the pending trials are submitted."""

    sweep: str
    out_dir: Path
    total: int
    done: int
    pending: int
    cpus_per_trial: float
    cluster_cpus: float
    nodes: int
    address: str


@dataclass(frozen=True)
class TrialDone:
    """A trial finished; its line is in results.jsonl."""

    record: dict[str, Any]
    finished: int
    pending: int


@dataclass(frozen=True)
class TrialFailed:
    """A trial raised; its line (``status: failed``, the error) is in results.jsonl, and a rerun tries it again."""

    trial_id: str
    error: str
    finished: int
    pending: int


SweepEvent = SweepStarted | TrialDone | TrialFailed


@dataclass
class SweepResult:
    """What a ``run_sweep`` call did."""

    out_dir: Path
    results_path: Path
    ran: list[dict[str, Any]] = field(default_factory=list)
    failed: list[dict[str, Any]] = field(default_factory=list)
    skipped: int = 0


def default_out_dir(sweep: Sweep, root: Path = Path("runs")) -> Path:
    return root / sweep.name


def read_results(path: Path) -> list[dict[str, Any]]:
    """Every line of a results.jsonl (a torn last line, from a kill mid-write, is dropped)."""
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(rec, dict) and "trial" in rec:
            out.append(rec)
    return out


def done_trials(out_dir: Path) -> set[str]:
    """The ids of the trials with an ``ok`` line in ``out_dir/results.jsonl``."""
    return {r["trial"] for r in read_results(out_dir / RESULTS) if r.get("status") == "ok"}


TRIALS = "trials.json"


def write_trials(sweep: Sweep, out_dir: Path) -> Path:
    """``trials.json``: the current sweep file's trials (id, params, seed), what ``sweep-report`` counts (lines
    of an earlier version of the sweep stay in results.jsonl but are not this sweep's)."""
    path = out_dir / TRIALS
    path.write_text(json.dumps([{"trial": t.trial_id, "params": t.params, "seed": t.seed} for t in sweep.trials],
                               indent=1, default=str) + "\n")
    return path


def _append(path: Path, record: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(record, sort_keys=True, default=str) + "\n")
        f.flush()
        os.fsync(f.fileno())


def _check_out_dir(sweep: Sweep, out_dir: Path) -> None:
    if out_dir.exists() and not out_dir.is_dir():
        raise MissionError(f"--out {out_dir} is a file", hint="pass a directory")
    old = out_dir / "sweep.yaml"
    if old.exists():
        from swarmctl.mission.load import parse_mission_yaml

        try:
            name = parse_mission_yaml(old.read_text(), str(old)).get("name")
        except (SwarmctlError, AttributeError):
            name = None
        if name not in (None, sweep.name):
            raise MissionError(f"{out_dir} holds sweep {name!r}, not {sweep.name!r}",
                               hint="pass another --out, or remove that directory")


def _check_address(address: str) -> None:
    """Refuse a ``HOST:PORT`` where nothing listens (Ray itself would retry for minutes); ``auto`` and
    ``ray://`` addresses are left to Ray."""
    import socket

    host, sep, port = address.rpartition(":")
    if address == "auto" or "://" in address or not sep or not port.isdigit():
        return
    try:
        with socket.create_connection((host, int(port)), timeout=5.0):
            pass
    except OSError as err:
        raise MissionError(f"--address {address}: no Ray head answers there ({err.strerror or err})",
                           hint="start one with `ray start --head --port PORT` and pass its HOST:PORT, or leave "
                           "--address out for a local Ray") from None


def _trial_remote(task: TrialTask) -> dict[str, Any]:
    """The Ray task: the trial, plus the node it ran on."""
    import ray

    ctx = ray.get_runtime_context()
    record = run_trial(task)
    record["node"] = {"id": ctx.get_node_id(), "ip": ray.util.get_node_ip_address(), "pid": os.getpid()}
    return record


def run_sweep(
    sweep: Sweep,
    out_dir: Path,
    *,
    address: str | None = None,
    num_cpus: int | None = None,
    on_event: Callable[[SweepEvent], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    max_trials: int | None = None,
) -> SweepResult:
    """Run every trial of ``sweep`` not yet done in ``out_dir`` on Ray, and record each as it finishes.

    Args:
        sweep: the loaded sweep (every trial already validated: ``load_sweep``).
        out_dir: the sweep directory.
        address: an existing Ray cluster (``ray start --head``'s address, or ``auto``); None: if this process
            has no Ray yet, a local one with ``num_cpus`` CPUs (default: every core), no dashboard, stopped at the
            end. A Ray this process already runs is used as it is (and left running).
        on_event: progress. should_stop: polled about twice a second; True cancels what is not finished.
        max_trials: submit at most this many of the pending trials (a test's "killed after k").

    Raises:
        MissionError: a trial needs more CPUs than any node has. Interrupted: ``should_stop`` (or Ctrl-C).
    """
    out_dir.mkdir(parents=True, exist_ok=True)
    _check_out_dir(sweep, out_dir)
    (out_dir / "sweep.yaml").write_text(sweep.path.read_text())
    write_trials(sweep, out_dir)
    results_path = out_dir / RESULTS
    result = SweepResult(out_dir, results_path)
    done = done_trials(out_dir)
    pending = [t for t in sweep.trials if t.trial_id not in done]
    result.skipped = len(sweep.trials) - len(pending)
    if max_trials is not None:
        pending = pending[:max_trials]
    if not pending:
        if on_event:
            on_event(SweepStarted(sweep.name, out_dir, len(sweep.trials), result.skipped, 0,
                                  sweep.cpus_per_trial, 0.0, 0, "none (nothing to run)"))
        return result

    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no usage report to the internet
    try:
        import ray
    except ImportError as err:
        raise MissionError(f"swarmctl sweep needs Ray ({err})",
                           hint='install it: .venv/bin/pip install "ray[default]" (or pip install -e ".[sweep]")') from None

    started = not ray.is_initialized()
    if started:
        if address is None:
            ray.init(num_cpus=num_cpus or os.cpu_count(), include_dashboard=False, log_to_driver=False,
                     configure_logging=False)
        else:
            _check_address(address)
            import swarmctl

            # The driver's swarmctl travels to every node (Ray's py_modules): the cluster's workers run the same
            # code as the driver, whatever swarmctl (if any) the nodes have installed.
            ray.init(address=address, log_to_driver=False, configure_logging=False,
                     runtime_env={"py_modules": [str(Path(swarmctl.__file__).parent)]})
    try:
        return _drive(sweep, out_dir, pending, result, on_event, should_stop, address)
    except KeyboardInterrupt:  # a second Ctrl-C outside the wait (while a line was written): it was written
        raise Interrupted(f"sweep {sweep.name!r} interrupted: {len(result.ran)} trial(s) finished in this run",
                          hint="run the same command again: it skips the finished trials") from None
    finally:
        if started:
            ray.shutdown()


def _drive(sweep: Sweep, out_dir: Path, pending: list, result: SweepResult,
           on_event: Callable[[SweepEvent], None] | None, should_stop: Callable[[], bool] | None,
           address: str | None) -> SweepResult:
    import ray

    cpus = sweep.cpus_per_trial
    nodes = [n for n in ray.nodes() if n.get("Alive")]
    biggest = max((n.get("Resources", {}).get("CPU", 0.0) for n in nodes), default=0.0)
    if cpus > biggest:
        raise MissionError(
            f"{sweep.path}: a trial reserves {cpus:g} CPUs (eval.cpus_per_trial) but the largest Ray node has "
            f"{biggest:g}", hint="lower eval.cpus_per_trial, or add a bigger node to the cluster")
    spec = sweep.spec
    options = (spec.train if spec.run == "train" else spec.eval).model_dump()
    remote = ray.remote(_trial_remote).options(num_cpus=cpus, max_retries=0)
    refs: dict[Any, str] = {}
    for t in pending:
        task = TrialTask(t.trial_id, t.params, t.seed, t.mission, (out_dir / t.trial_id).absolute(), spec.run,
                         t.train_options if spec.run == "train" and t.train_options else options,
                         policy=sweep.policy_spec, binary=sweep.binary,
                         tensorboard_dir=(out_dir / "tensorboard" / t.trial_id).absolute() if spec.tensorboard
                         else None)
        refs[remote.remote(task)] = t.trial_id
    total_cpus = float(ray.cluster_resources().get("CPU", 0.0))
    if on_event:
        on_event(SweepStarted(sweep.name, out_dir, len(sweep.trials), result.skipped, len(pending), cpus,
                              total_cpus, len(nodes), address or "local"))
    waiting = list(refs)
    interrupted = False
    deadline: float | None = None
    while waiting:
        try:
            if not interrupted and should_stop is not None and should_stop():
                raise KeyboardInterrupt
            ready, waiting = ray.wait(waiting, num_returns=1, timeout=0.5)
        except KeyboardInterrupt:
            if interrupted:  # a second Ctrl-C: stop waiting for the cancelled trials
                break
            interrupted = True
            deadline = time.monotonic() + CANCEL_GRACE_S
            for ref in waiting:
                ray.cancel(ref, force=False, recursive=True)  # a running trial gets KeyboardInterrupt
            continue
        for ref in ready:
            _collect(ref, refs[ref], result, len(waiting), on_event)
        if deadline is not None and time.monotonic() > deadline:
            break
    if interrupted:
        raise Interrupted(
            f"sweep {sweep.name!r} interrupted: {len(result.ran)} trial(s) finished in this run, "
            f"{len(result.ran) + result.skipped} of {len(sweep.trials)} done in {out_dir}",
            hint="run the same command again: it skips the finished trials")
    return result


def _collect(ref: Any, trial_id: str, result: SweepResult, left: int,
             on_event: Callable[[SweepEvent], None] | None) -> None:
    import ray
    from ray.exceptions import RayTaskError, TaskCancelledError, WorkerCrashedError

    try:
        record = ray.get(ref)
    except TaskCancelledError:
        return
    except (RayTaskError, WorkerCrashedError) as err:
        cause = getattr(err, "cause", None)
        if isinstance(cause, Interrupted | KeyboardInterrupt):
            return  # cancelled while running: not a failure, the rerun runs it
        user = isinstance(cause, SwarmctlError)
        text = cause.message if isinstance(cause, SwarmctlError) else f"{type(cause or err).__name__}: {cause or err}"
        rec: dict[str, Any] = {"trial": trial_id, "status": "failed", "error": text, "time": time.time()}
        if not user:
            rec["traceback"] = str(err)  # a bug in a trial: its traceback, as Ray reports it
        _append(result.results_path, rec)
        result.failed.append(rec)
        if on_event:
            on_event(TrialFailed(trial_id, text, len(result.ran) + len(result.failed), left))
        return
    record["time"] = time.time()
    _append(result.results_path, record)
    result.ran.append(record)
    if on_event:
        on_event(TrialDone(record, len(result.ran) + len(result.failed), left))


__all__ = ["RESULTS", "SweepEvent", "SweepResult", "SweepStarted", "TrialDone", "TrialFailed",
           "default_out_dir", "done_trials", "read_results", "run_sweep"]
