"""The live processes: the agent loop (`agent_loop`), the recorder (`recorder`), `fiedler run`'s
orchestrator (`orchestrator`), stop flags from signals (`signals`), the terminal status table
(`status_view`) and the JIT cache of the compiled tick (`jit_cache`)."""
