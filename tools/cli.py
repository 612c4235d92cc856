"""What every cilm command shares: quiet library logs, and bad input as one line on stderr."""

from __future__ import annotations

import logging
import os
import sys
import warnings
from collections.abc import Callable

# Errors that mean "the input is wrong": reported as one line with exit code 2, no traceback.
USER_ERRORS = (ValueError, FileExistsError, FileNotFoundError, NotADirectoryError, PermissionError)
EXIT_BAD_INPUT = 2


def quiet_libraries() -> None:
    """Silence start-up noise that says nothing about the user's run (torchcodec's FFmpeg probe)."""
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    warnings.filterwarnings("ignore", module="torchcodec")
    for name in ("torchcodec", "lerobot.utils.import_utils"):
        logging.getLogger(name).setLevel(logging.ERROR)


def run(command: str, body: Callable[[], int | None]) -> int:
    """Run ``body``; turn a user error into ``command: error: ...`` on stderr and exit code 2."""
    quiet_libraries()
    try:
        return body() or 0
    except USER_ERRORS as err:
        print(f"{command}: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
