"""Child process of :class:`checks.CliWorker`: reads a JSON command line per line, answers with its outcome.

Run as a script; a crash in native code ends this process with a signal, which the parent reports.
"""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/: the fuzz package's helpers

from fuzz.checks import run_cli


def main() -> None:
    """Serve command lines from stdin until it closes."""
    # Native libraries print to file descriptor 1 directly: keep the replies on a private copy of it.
    replies = os.fdopen(os.dup(1), "w")
    os.dup2(2, 1)
    for line in sys.stdin:
        print(json.dumps(run_cli(json.loads(line))), file=replies, flush=True)


if __name__ == "__main__":
    main()
