"""`python -m compo_offline` runs the `compo` CLI."""

from compo_offline.cli import main

main()
