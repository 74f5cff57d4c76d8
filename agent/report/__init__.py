"""What a finished run means, from its MCAP log: `write_report` (agent.report.write) writes the
report folder from `metrics` (the numbers), `figures` and `drawing` (the PNGs), `animation` (the
GIF) and `page` (index.html); `summary` prints the table the CLI shows; `verdict` is what a run
exits with. Reads the log; writes nothing the runtime depends on. Nothing is re-exported here,
so importing `verdict` (the runtime does) loads none of the report."""
