"""ArduPilot SITL: getting the binary, launching a swarm of instances, and the MAVLink surrogate copter."""
