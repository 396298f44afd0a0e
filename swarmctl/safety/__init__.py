"""The safety rules every command passes through (speed clamp, shields, geofence, stale telemetry, link loss)
and the watchdog that holds, then lands, a swarm whose control loop stalls.

Pure rules over arrays and a thread: no vehicle code, so the flight runtime (``fly``), the live ``World``
(``vehicles``) and an onboard agent all run the same monitor.
"""
