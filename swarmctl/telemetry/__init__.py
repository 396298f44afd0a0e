"""Telemetry sinks (MQTT) and flight logs."""
