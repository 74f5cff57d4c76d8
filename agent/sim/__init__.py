"""The reference simulator: N robots in one process, each running the core's tick
(`simulator`), and the random and scripted start poses it is fed (`scenarios`)."""
