"""What the `blender --background` recipes share: their log lines, their one-line failure, and
their arguments (those after Blender's `--`)."""

from __future__ import annotations

import sys
import time

T0 = time.monotonic()


def say(msg: str) -> None:
    print(f"recipe [{time.monotonic() - T0:6.1f} s] {msg}", flush=True)


def fail(msg: str) -> None:
    print(f"recipe: FAILED: {msg}", file=sys.stderr, flush=True)
    sys.exit(1)


def script_args() -> list[str]:
    """The recipe's own arguments: what follows `--` on Blender's command line."""
    return sys.argv[sys.argv.index("--") + 1:] if "--" in sys.argv else []
