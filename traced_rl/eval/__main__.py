"""``python -m traced_rl.eval``: see :mod:`traced_rl.eval.cli`."""

from traced_rl.eval.cli import main

raise SystemExit(main())
