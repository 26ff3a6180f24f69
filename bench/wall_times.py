"""Wall time of `fieldgraph demo` (all three presets, every output) and of the test suite, as a user
runs them from the venv; printed beside the issue's limits (2 min, 10 min).

    .venv/bin/python bench/wall_times.py [--skip-tests] [--images]

``--images`` also times ``fieldgraph demo --vo images`` (limit 10 min) twice: a first run with an
empty render cache, and a second that finds its renders cached.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def timed(cmd: list[str]) -> tuple[float, int]:
    t0 = time.perf_counter()
    rc = subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                        env={**os.environ, "PYTHONUNBUFFERED": "1"}).returncode
    return time.perf_counter() - t0, rc


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--skip-tests", action="store_true")
    ap.add_argument("--images", action="store_true")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as d:
        t, rc = timed([str(BIN / "fieldgraph"), "-q", "demo", "-o", d])
        rows.append(("fieldgraph demo (open, net, net-multipath)", t, rc, 120.0))
    if args.images:
        with tempfile.TemporaryDirectory() as cache:
            os.environ["XDG_CACHE_HOME"] = cache
            for label in ("first run, empty cache", "second run, cached renders"):
                with tempfile.TemporaryDirectory() as d:
                    t, rc = timed([str(BIN / "fieldgraph"), "-q", "demo", "--vo", "images", "-o", d])
                rows.append((f"fieldgraph demo --vo images ({label})", t, rc, 600.0))
    if not args.skip_tests:
        t, rc = timed([str(BIN / "python"), "-m", "pytest", "-q", "-p", "no:cacheprovider"])
        rows.append(("pytest (whole suite)", t, rc, 600.0))
    print(f"{'command':<66} {'wall s':>8} {'limit s':>8} {'exit':>5}")
    for name, t, rc, lim in rows:
        print(f"{name:<66} {t:>8.1f} {lim:>8.0f} {rc:>5d}")


if __name__ == "__main__":
    main()
