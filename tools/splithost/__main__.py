"""`python -m tools.splithost up|down|fault NAME|status|run-loop` (see tools/splithost/cli.py)."""

from .cli import main

raise SystemExit(main())
