"""`python -m fiedler.agent.cli`: how `fiedler run` starts its children."""

from fiedler.agent.cli.main import main

main()
