"""The JSONL flight log: written line by line, read back as arrays, robust to a cut-off last line."""

from __future__ import annotations

import numpy as np
import pytest

from swarmctl.errors import MissionError
from swarmctl.telemetry.flightlog import FlightLog, read_flightlog


def write_log(path, steps=3, cut_last=False):
    with FlightLog(path) as log:
        log.header(mission="m", agent_names=["uav_0", "uav_1"], starts_m=np.zeros((2, 2)),
                   targets_m=np.ones((2, 2)), threshold_m=1.0, min_separation_m=1.0)
        for k in range(steps):
            pos = np.array([[k, 0.0], [0.0, k + 2.0]])
            log.step(t_s=0.3 * k, step=k, pos_m=pos, vel_m_s=np.zeros((2, 2)), cmd_m_s=np.full((2, 2), np.nan),
                     verdict={"action": "FLY" if k < 2 else "HOLD", "trips": []}, formation_error_m=float(k),
                     min_separation_m=np.float64(2.0 + k))
        log.event(1.0, "land", "land all")
        log.summary({"outcome": "formed"})
    if cut_last:
        text = path.read_text()
        path.write_text(text[: len(text) - 10])


def test_round_trip(tmp_path):
    p = tmp_path / "f.jsonl"
    write_log(p)
    rec = read_flightlog(p)
    assert rec.pos_m.shape == (3, 2, 2) and rec.t_s.tolist() == pytest.approx([0.0, 0.3, 0.6])
    assert np.isnan(rec.cmd_m_s).all()  # NaN is written as null and read back as NaN
    assert rec.actions == ["FLY", "FLY", "HOLD"]
    assert rec.min_separation_m.tolist() == [2.0, 3.0, 4.0]
    assert rec.summary == {"type": "summary", "outcome": "formed"}
    assert rec.events[0]["kind"] == "land"
    np.testing.assert_array_equal(rec.targets_m, np.ones((2, 2)))


def test_cut_off_last_line_is_tolerated(tmp_path):
    p = tmp_path / "f.jsonl"
    write_log(p, cut_last=True)
    rec = read_flightlog(p)
    assert rec.summary is None and len(rec.t_s) == 3


def test_corrupt_middle_line_names_file_and_line(tmp_path):
    p = tmp_path / "f.jsonl"
    write_log(p)
    lines = p.read_text().splitlines()
    lines[2] = "{not json"
    p.write_text("\n".join(lines) + "\n")
    with pytest.raises(MissionError, match=r"f.jsonl:3: not a JSON line"):
        read_flightlog(p)


def test_writes_after_close_are_dropped(tmp_path):
    log = FlightLog(tmp_path / "f.jsonl")
    log.close()
    log.event(0.0, "x", "late")  # no error: the runtime may log from the watchdog thread after the end
    log.close()
    assert (tmp_path / "f.jsonl").read_text() == ""
