"""Streaming benchmark of the cached engine (issue 5): writes a JSON report and prints a table.

    python bench/stream_bench.py [--out bench/stream_bench.json] [any `intercmdm bench` option]

The same as `intercmdm bench --out FILE` (see intercmdm_core/cli/bench.py for what is measured).
"""
from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from intercmdm_core.cli.bench import cmd_bench  # noqa: E402


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if "--out" not in argv:
        argv += ["--out", str(ROOT / "bench" / "stream_bench.json")]
    return cmd_bench(argv)


if __name__ == "__main__":
    sys.exit(main())
