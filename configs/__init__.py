"""The example experiments shipped with fiedler (`fiedler config list`)."""
