"""Flying: the torch-free policy, the safety monitor and the flight runtime."""
