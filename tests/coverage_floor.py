"""The coverage floors of `make test`: after ``coverage combine``, print the total and the safety
core's line coverage, and exit 1 when the total or a safety module falls below its floor.

    python tests/coverage_floor.py [--data-file .coverage]

The total's floor is ``[tool.coverage.report] fail_under`` in pyproject.toml; each safety
module's is in ``SAFETY_FLOORS``: what it had when the floor was set (docs/testing.md), so a
change may add lines to a safety module only together with the tests that run them.
"""

from __future__ import annotations

import argparse
import io
import sys
from pathlib import Path

import coverage

REPO = Path(__file__).resolve().parents[1]
SAFETY_FLOORS = {
    "runtime/safety/envelope.py": 99.5,
    "runtime/safety/supervisor.py": 98.0,
    "interfaces/can/codec.py": 97.5,
    "interfaces/can/endpoint.py": 95.0,
    "runtime/kinematics.py": 100.0,
    "runtime/scoring/reward.py": 99.0,
    "runtime/safety/cruise.py": 100.0,
}
"""Line coverage (%) each safety module keeps: the envelope, the supervisor, the CAN receiver
(codec and endpoint), the kinematics, the reward and the cruise rule. Each is what the whole suite
gave it under ``make test`` (docs/testing.md: envelope 100, supervisor 98.2, codec 98.3, endpoint
96.1, kinematics 100, reward 99.3, cruise 100), rounded down to the half per cent; the CAN codec's
and endpoint's a step lower (97.5, 95.0), since some of their lines run in the receive and
reconnect threads, whose timing varies from run to run. A change may add lines to a safety module
only together with the tests that run them."""


def percent(cov: coverage.Coverage, path: Path) -> float:
    _, statements, _, missing, _ = cov.analysis2(str(path))
    return 100.0 * (len(statements) - len(missing)) / len(statements) if statements else 100.0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data-file", default=".coverage", help="the combined coverage data (default .coverage)")
    args = p.parse_args(argv)
    cov = coverage.Coverage(data_file=args.data_file, config_file=str(REPO / "pyproject.toml"))
    cov.load()
    report = io.StringIO()
    total = cov.report(file=report, skip_covered=True, sort="cover")
    print(report.getvalue(), end="")
    floor = float(cov.get_option("report:fail_under") or 0.0)
    failed = []
    print(f"\n{'safety module':<30}{'lines':>8}{'floor':>8}")
    for rel, module_floor in SAFETY_FLOORS.items():
        got = percent(cov, REPO / rel)
        print(f"{rel:<30}{got:>7.1f}%{module_floor:>7.1f}%")
        if got < module_floor:
            failed.append(f"{rel} {got:.1f} % < {module_floor:.1f} %")
    print(f"{'total':<30}{total:>7.1f}%{floor:>7.1f}%")
    if total < floor:
        failed.append(f"total {total:.1f} % < {floor:.1f} %")
    for line in failed:
        print(f"coverage below its floor: {line}", file=sys.stderr)
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
