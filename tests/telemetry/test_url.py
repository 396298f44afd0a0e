"""Broker URLs: parsing, defaults, precedence (flag > env > mission), and errors that name their source."""

from __future__ import annotations

from pathlib import Path

import pytest

from swarmctl.errors import MissionError
from swarmctl.mission import mission_from_dict
from swarmctl.telemetry.mqtt import parse_mqtt_url, resolve_mqtt_config


def test_full_url() -> None:
    cfg = parse_mqtt_url("mqtt://alice:s%40cret@broker.lan:1884/lab/swarm1", env={})
    assert (cfg.host, cfg.port, cfg.tls) == ("broker.lan", 1884, False)
    assert (cfg.username, cfg.password, cfg.prefix) == ("alice", "s@cret", "lab/swarm1")
    assert cfg.topics("tri").drone_state(2) == "lab/swarm1/swarm/tri/drone/2/state"
    assert cfg.topics("my mission/x").cmd == "lab/swarm1/swarm/my_mission_x/cmd"


def test_defaults_and_redaction() -> None:
    cfg = parse_mqtt_url("mqtt://host", env={})
    assert (cfg.port, cfg.prefix, cfg.username, cfg.password) == (1883, "swarmctl", None, None)
    tls = parse_mqtt_url("mqtts://u:pw@host/", env={})
    assert (tls.port, tls.tls) == (8883, True)
    assert tls.redacted_url() == "mqtts://u:***@host:8883/swarmctl"
    assert "pw" not in repr(tls)


def test_password_from_env_when_url_has_none() -> None:
    cfg = parse_mqtt_url("mqtt://vehicle@host/p", env={"SWARMCTL_MQTT_PASSWORD": "from-env"})
    assert cfg.password == "from-env"


@pytest.mark.parametrize(
    ("url", "match"),
    [
        ("http://host", "scheme must be mqtt:// or mqtts://"),
        ("mqtt://", "names no broker host"),
        ("mqtt://host:99999", "not a valid URL"),
        ("mqtt://host/a/+/b", "may not contain"),
        ("mqtt://host/?foo=1", "unknown query parameter"),
        ("mqtt://host/?ca=/etc/hostname", "TLS files were given but the URL is mqtt://"),
    ],
)
def test_bad_urls_name_the_flag(url: str, match: str) -> None:
    with pytest.raises(MissionError, match=match) as err:
        parse_mqtt_url(url, source="--mqtt", env={})
    assert str(err.value).startswith("--mqtt ")


def test_password_never_in_error() -> None:
    with pytest.raises(MissionError) as err:
        parse_mqtt_url("mqtt://u:hunter2@host:99999", env={})
    assert "hunter2" not in str(err.value) and "***" in str(err.value)


def test_tls_files(tmp_path: Path) -> None:
    ca = tmp_path / "ca.pem"
    ca.write_text("x")
    cfg = parse_mqtt_url("mqtts://host", ca=ca, env={})
    assert cfg.ca_path == ca
    cfg = parse_mqtt_url(f"mqtts://host/?ca={ca}", env={})
    assert cfg.ca_path == ca
    with pytest.raises(MissionError, match=r"--mqtt-cert '.*nope.pem': no such file"):
        parse_mqtt_url("mqtts://host", cert=tmp_path / "nope.pem", env={})
    with pytest.raises(MissionError, match="--mqtt-key was given without --mqtt-cert"):
        parse_mqtt_url("mqtts://host", key=ca, env={})


def test_precedence_flag_env_mission() -> None:
    env = {"SWARMCTL_MQTT_URL": "mqtt://envhost/p"}
    assert resolve_mqtt_config("mqtt://flaghost", mission_url="mqtt://mhost", env=env).host == "flaghost"
    assert resolve_mqtt_config(None, mission_url="mqtt://mhost", env=env).host == "envhost"
    assert resolve_mqtt_config(None, mission_url="mqtt://mhost", env={}).host == "mhost"
    assert resolve_mqtt_config(None, env={}) is None
    with pytest.raises(MissionError, match="^SWARMCTL_MQTT_URL 'ftp://x'"):
        resolve_mqtt_config(None, env={"SWARMCTL_MQTT_URL": "ftp://x"})
    with pytest.raises(MissionError, match="^mission telemetry.mqtt_url 'mqtt://h:0x'"):
        resolve_mqtt_config(None, mission_url="mqtt://h:0x", env={})


def _mission(telemetry: dict) -> dict:
    return {
        "name": "t",
        "drones": [{"start_m": [0, 0]}, {"start_m": [0, 3]}],
        "formation": {"targets_m": [[2, 2], [4, 4]]},
        "telemetry": telemetry,
    }


def test_mission_telemetry_section() -> None:
    m = mission_from_dict(_mission({"mqtt_url": "mqtt://vehicle@host/p", "rate_hz": 2}), source="t.yaml")
    assert m.telemetry.mqtt_url == "mqtt://vehicle@host/p" and m.telemetry.rate_hz == 2.0
    assert mission_from_dict(_mission({}), source="t.yaml").telemetry.mqtt_url is None
    with pytest.raises(MissionError, match=r"telemetry: mqtt_url must start with mqtt:// or mqtts://"):
        mission_from_dict(_mission({"mqtt_url": "http://host"}), source="t.yaml")
    with pytest.raises(MissionError, match=r"telemetry.rate_hz"):
        mission_from_dict(_mission({"rate_hz": 0}), source="t.yaml")
