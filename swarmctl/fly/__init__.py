"""Flying: the torch-free policy and the flight runtime (the safety monitor is `swarmctl.safety`)."""
