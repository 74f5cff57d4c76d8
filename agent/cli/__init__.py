"""The `fiedler` command: `main` (the typer app and the offline commands), one module per
command family (`processes`: agent, bridge, mocap, record; `fleet`: run, estop, router;
`hardware`: virtual-create, vicon-emulator; `security`: keys), `options` (the shared options,
declared once) and `common` (the checks every command shares). What the processes do is in
agent/runtime/."""

from fiedler.agent.runtime import jit_cache as _jit_cache

# Before anything below imports numba: the compiled tick is cached where `fiedler run` checks it.
_jit_cache.use_project_cache()
