"""Test-suite configuration: the hypothesis profiles.

``ci`` (the default) is derandomized, so every run tries the same examples and a failure found
once is found again; ``dev`` explores new examples each run (``--hypothesis-profile=dev``).
Deadlines are off: timing on a loaded machine is no property of a reader, and each fuzz test
carries its own ``pytest.mark.timeout`` against hangs.
"""
from hypothesis import HealthCheck, settings

settings.register_profile('ci', derandomize=True, deadline=None, print_blob=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.register_profile('dev', deadline=None, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile('ci')
