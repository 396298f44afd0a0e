"""Publish a surrogate flight over MQTT and measure what publishing costs the loop.

Steps FormationEnv with the greedy policy in real time (one step per --period-s), reporting every drone's
state and the swarm status to a sink each step, as the flight loop does. Runs the same loop twice, with a
NullSink and with an MqttSink, and prints the per-step work (env step + sink calls) of each, plus the sink's
counters. docs/mqtt.md's captured session was published by this script.

    python benchmarks/mqtt_publish.py --mqtt mqtt://vehicle:PASS@127.0.0.1:1883/swarmctl --seconds 3
"""

from __future__ import annotations

import argparse
import asyncio
import threading
import time

import numpy as np

from swarmctl.envs import FormationEnv
from swarmctl.mission import load_mission
from swarmctl.sim.greedy import GreedyParams, greedy_actions
from swarmctl.telemetry.mqtt import MqttSink, parse_mqtt_url
from swarmctl.telemetry.sink import NullSink, TelemetrySink


def run(mission_path: str, sink: TelemetrySink, steps: int, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Real-time surrogate loop; returns each step's work duration and the part spent in sink calls, seconds.

    Shapes: returns two (steps,) arrays."""
    m = load_mission(mission_path)
    env = FormationEnv(m, num_envs=1)
    gp = GreedyParams.from_mission(m)
    env.reset()
    durations = np.empty(steps)
    in_sink = np.empty(steps)
    t_start = time.perf_counter()
    for k in range(steps):
        tick = t_start + k * period_s
        while (now := time.perf_counter()) < tick:
            time.sleep(min(tick - now, 0.005))
        t0 = time.perf_counter()
        _, _, _, _, info = env.step(greedy_actions(env.world.pos_m, env.world.vel_m_s, env.targets_m, gp))
        pos, vel = env.world.pos_m[0], env.world.vel_m_s[0]
        t1 = time.perf_counter()
        for i in range(m.n_drones):
            sink.drone_state(
                i,
                {
                    "time_s": round(k * period_s, 3),
                    "pos_m": [round(float(pos[i, 0]), 3), round(float(pos[i, 1]), 3), m.altitude_m],
                    "vel_m_s": [round(float(vel[i, 0]), 3), round(float(vel[i, 1]), 3)],
                    "mode": "surrogate",
                    "armed": True,
                    "battery": None,
                    "link_age_s": 0.0,
                },
            )
        sink.swarm_status(
            {
                "time_s": round(k * period_s, 3),
                "formation_error_m": round(float(np.linalg.norm(pos - env.targets_m[0], axis=-1).mean()), 3),
                "min_separation_m": round(float(info["min_separation_m"][0]), 3),
                "verdict": "ok",
            }
        )
        t2 = time.perf_counter()
        durations[k], in_sink[k] = t2 - t0, t2 - t1
    return durations, in_sink


def listen_for_commands(url: str, mission: str) -> None:
    """Print every accepted operator command (a background thread; needs $SWARMCTL_CMD_SECRET)."""
    from swarmctl.telemetry.commands import CommandVerifier, command_stream, load_secret

    verifier = CommandVerifier(load_secret(), mission, not_before_s=time.time())

    async def listen() -> None:
        async for cmd in command_stream(parse_mqtt_url(url), verifier):
            print(f"accepted operator command: {cmd.kind} from {cmd.operator}", flush=True)

    threading.Thread(target=asyncio.run, args=(listen(),), daemon=True).start()


def _line(name: str, d: np.ndarray) -> str:
    return (
        f"{name:>14}: median {np.median(d) * 1e6:7.1f} us, p99 {np.percentile(d, 99) * 1e6:7.1f} us, "
        f"max {d.max() * 1e6:8.1f} us over {len(d)} steps"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--mqtt", required=True, help="broker URL (the vehicle user)")
    ap.add_argument("--mission", default="missions/triangle.yaml")
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--period-s", type=float, default=0.02)
    ap.add_argument("--rate-hz", type=float, default=5.0)
    ap.add_argument("--skip-baseline", action="store_true", help="only the MQTT run")
    ap.add_argument("--commands", action="store_true", help="also accept operator commands and print them")
    args = ap.parse_args()
    steps = int(args.seconds / args.period_s)
    if not args.skip_baseline:
        d, s = run(args.mission, NullSink(), steps, args.period_s)
        print(_line("NullSink step", d))
        print(_line("NullSink calls", s))
    name = load_mission(args.mission).name
    if args.commands:
        listen_for_commands(args.mqtt, name)
    sink = MqttSink(parse_mqtt_url(args.mqtt), name, role="demo", rate_hz=args.rate_hz).start()
    if not sink.wait_connected(5.0):
        raise SystemExit(f"could not connect: {sink.stats().last_error}")
    try:
        d, s = run(args.mission, sink, steps, args.period_s)
    finally:
        sink.close()
    print(_line("MqttSink step", d))
    print(_line("MqttSink calls", s))
    print(sink.stats())


if __name__ == "__main__":
    main()
