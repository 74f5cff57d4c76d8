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

    kernels.warm()
