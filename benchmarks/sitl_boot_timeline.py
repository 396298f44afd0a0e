"""Measure the boot timeline of a SITL swarm through swarmctl's launcher: when each readiness stage first appears.

    .venv/bin/python benchmarks/sitl_boot_timeline.py missions/triangle.yaml \
        --binary PATH/arducopter --speedup 1 --run-dir /tmp/boot

Prints, per drone, the wall seconds from process start to the first heartbeat, the 3D GPS fix, the pre-arm
bit, EKF_STATUS_REPORT with an absolute position, the first LOCAL_POSITION_NED and GUIDED accepted (ready),
plus the wall time of the first STATUSTEXTs that mark the EKF's progress. Multiply by --speedup for vehicle time. The swarm is stopped at the end.
"""

from __future__ import annotations

import argparse
import asyncio
import time
from pathlib import Path


async def main(mission_path: Path, binary: Path | None, speedup: float, run_dir: Path, surrogate: bool) -> None:
    from swarmctl.mission import load_mission
    from swarmctl.sitl.launcher import SitlFleet

    mission = load_mission(mission_path)
    first: dict[tuple[int, str], float] = {}
    texts: dict[tuple[int, str], float] = {}
    t0 = time.monotonic()

    def progress(statuses) -> None:  # list[InstanceStatus]
        now = time.monotonic() - t0
        for st, link in zip(statuses, fleet._links, strict=False):
            snap = link.snapshot
            flags = {"heartbeat": snap.heartbeat_at is not None, "3D fix": snap.gps_fix_type >= 3,
                     "pre-arm": snap.prearm_ok, "EKF pos": snap.ekf_pos_ok,
                     "LOCAL_POS": snap.local_position_seen, "GUIDED ok": st.ready}
            for label, on in flags.items():
                if on:
                    first.setdefault((st.drone_id, label), now)
            for text in snap.texts:
                texts.setdefault((st.drone_id, text), now)

    fleet = SitlFleet(mission, run_dir=run_dir, binary=binary, surrogate=surrogate, speedup=speedup,
                      mission_path=mission_path, timeout_s=300, on_progress=progress)
    async with fleet:
        total = time.monotonic() - t0
    print(f"{mission.name}: {mission.n_drones} instances, speedup {speedup:g}, all ready after {total:.1f} wall s")
    for i in range(mission.n_drones):
        cells = []
        for label in ("heartbeat", "3D fix", "pre-arm", "EKF pos", "LOCAL_POS", "GUIDED ok"):
            t = first.get((i, label))
            cells.append(f"{label} {t:5.1f}" if t is not None else f"{label}    -")
        print(f"uav_{i}: " + "  ".join(cells))
        for (d, text), t in sorted(texts.items(), key=lambda kv: kv[1]):
            if d == i and ("EKF" in text or "GPS" in text or "origin" in text.lower()):
                print(f"    {t:5.1f} s  {text}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("mission", type=Path)
    ap.add_argument("--binary", type=Path)
    ap.add_argument("--surrogate", action="store_true")
    ap.add_argument("--speedup", type=float, default=1.0)
    ap.add_argument("--run-dir", type=Path, required=True)
    a = ap.parse_args()
    asyncio.run(main(a.mission, a.binary, a.speedup, a.run_dir.absolute(), a.surrogate))
