"""``python -m dclpose <command>``: the same entry as the ``dclpose`` command (dclpose/cli.py)."""

from dclpose.cli import main

raise SystemExit(main())
