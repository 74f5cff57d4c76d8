"""What crosses the network: the one wire schema (`wire`), the Zenoh session (`transport`),
per-robot streams (`streams`), the emergency stop (`estop`) and the fleet's certificates
(`security`). Imports the core and the config models, never the log, report, runtime or CLI."""
