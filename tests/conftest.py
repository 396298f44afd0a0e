"""Project-wide test settings. Fixtures specific to a package live in that package's tests/ folder."""

from hypothesis import HealthCheck, settings

# The machine is small and shared: no per-example deadline, so property tests never fail on timing.
settings.register_profile("swarmctl", deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("swarmctl")
