"""The `fiedler` command: `main` (the typer app and the offline commands), `runtime` (the
process commands: run, agent, bridge, mocap, record, ...), `security` (certificates) and
`common` (what every command shares)."""

from fiedler.agent.runtime import jit_cache as _jit_cache

# Before anything below imports numba: the compiled tick is cached where `fiedler run` checks it.
_jit_cache.use_project_cache()
