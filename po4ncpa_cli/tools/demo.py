"""``make demo``: the main job on the default (small, CPU-friendly) configuration.

Trains PO4NCPA (the default agent, on the calibrated optical model) with ``po4ncpa train`` on its
default config (300 episodes on the batched torch engine, 8 side by side, about 10 min on a
2-core CPU (README)), into ``outputs/demo/<time>/`` (the only thing the demo changes; overrides
given on the command line are passed on), evaluates it against the baselines with ``po4ncpa
evaluate`` (which writes the report) and prints where the report is. Each step is the real
console script, run as a user would.
"""

from __future__ import annotations

import subprocess
import sys
from datetime import datetime
from pathlib import Path


def _po4ncpa(*args: str) -> None:
    cmd = [sys.executable, "-m", "po4ncpa_cli.cli", *args]
    print("+ po4ncpa " + " ".join(args), flush=True)
    code = subprocess.call(cmd)
    if code != 0:
        sys.exit(code)


def main(argv: list[str] | None = None) -> Path:
    overrides = list(sys.argv[1:] if argv is None else argv)
    run_dir = Path("outputs") / "demo" / datetime.now().strftime("%Y-%m-%d_%H-%M-%S")
    _po4ncpa("train", f"hydra.run.dir={run_dir}", *overrides)
    _po4ncpa("evaluate", f"run={run_dir}")
    reports = sorted(run_dir.glob("eval/*/report.md"))
    if not reports:
        print(f"po4ncpa demo: error: no report was written under {run_dir}/eval", file=sys.stderr)
        sys.exit(1)
    print(f"po4ncpa demo: done. Report: {reports[-1]}")
    return reports[-1]


if __name__ == "__main__":  # pragma: no cover
    main()
