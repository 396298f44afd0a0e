"""The onboard agent (``swarmctl agent``): one drone's own runtime, its actor, its safety monitor and its peers
over MQTT (docs/onboard.md). Torch-free: it imports numpy, MAVSDK (through ``vehicles``) and aiomqtt (through
``telemetry``) only."""
