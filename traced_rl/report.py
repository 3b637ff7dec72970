"""``python -m traced_rl.report``: see :mod:`traced_rl.eval.report`."""

from traced_rl.eval.report import main

if __name__ == "__main__":
    raise SystemExit(main())
