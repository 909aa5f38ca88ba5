"""Suite-wide test settings."""

from hypothesis import settings

# No per-example deadline: the property tests check results, not speed (speed lives in
# bench/), and on a loaded 2-core CI machine a 200 ms default deadline fails at random.
settings.register_profile("concord", deadline=None)
settings.load_profile("concord")
