"""Shared test settings: hypothesis without deadlines (CI has 2 loaded cores) and derandomized,
so a failure reproduces from the same clone."""

from hypothesis import HealthCheck, settings

settings.register_profile(
    "fiedler",
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow],
)
settings.load_profile("fiedler")


def pytest_sessionstart(session):
    """Compile the tick's kernels once before any test spawns agent processes, which then load
    them from the cache instead of compiling (and racing on the cache) all at once."""
    from fiedler.agent.runtime import jit_cache

    jit_cache.use_project_cache()  # the cache the agents' CLI uses, before numba is imported
    from fiedler.agent.sim import kernels  # the agent's kernels and the simulator's

    kernels.warm(tracked=True)  # tests of large fleets too, before two workers race to compile


# The tests that start fleets of processes (e2e: real-time or lockstep runs, netns labs; and
# the sweep's workers) run one after another on one pytest-xdist worker, so a real-time run
# shares the two cores with at most one single-process test, never with a second fleet: two
# fleets at once put the load average near 10–18 and starved recorders and mocaps beyond
# what the runs are built to hold (docs/decisions.md §34). An e2e test marked `light` starts
# no fleet (one short-lived process, or none) and runs beside them.
FLEET_FILES = frozenset({"test_sweep.py"})


def pytest_collection_modifyitems(config, items):
    import pytest

    for item in items:
        fleet = item.get_closest_marker("e2e") is not None \
            and item.get_closest_marker("light") is None
        if fleet or item.path.name in FLEET_FILES:
            item.add_marker(pytest.mark.xdist_group("fleet"))
