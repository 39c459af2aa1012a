"""Suite-wide settings.

Hypothesis is derandomized (its examples come from a fixed seed per test), so a run is
reproducible on any machine, as every other random generator in these tests is seeded.
"""
from hypothesis import settings

pytest_plugins = ["sitl_arducopter", "sitl_px4"]  # real SITL fixtures (SITL_CTL_ARDUCOPTER, SITL_CTL_PX4)

settings.register_profile("sitl_ctl", derandomize=True, print_blob=True)
settings.load_profile("sitl_ctl")
