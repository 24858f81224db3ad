"""``python -m dualgrasp_fg.bench --child``: the speed campaign's fresh process (one timed reconstruction)."""

import sys

from .campaigns import _child_main

if __name__ == "__main__":  # pragma: no cover - run as a separate process by speed_trial
    if sys.argv[1:] == ["--child"]:
        sys.exit(_child_main())
    sys.exit("usage: python -m dualgrasp_fg.bench --child  (reads a job as JSON on stdin)")
