"""``swarmctl monitor --web``: one page (package data, no CDN) that draws a swarm live from the broker, or replays
a flight log. ``server`` serves it (stdlib asyncio HTTP and Server-Sent Events), ``replay`` feeds a flight log
into the same view the broker feeds. See docs/monitor.md."""
