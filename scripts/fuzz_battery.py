"""Run the config fuzz test (tests/test_fuzz.py) with a larger budget and report what happened.

    python scripts/fuzz_battery.py [EXAMPLES]

Prints the cases tried, the exits by class (0: a complete run; 2: one-line bad input) per command and per
YAML-level edit, the slowest case, and pytest's verdict (a case that broke the contract fails the test and is
shown in pytest's output).
"""

from __future__ import annotations

import collections
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(examples: int) -> int:
    with tempfile.TemporaryDirectory() as work:
        report = Path(work) / "cases.jsonl"
        env = {**os.environ, "RLTAB_FUZZ_EXAMPLES": str(examples), "RLTAB_FUZZ_REPORT": str(report)}
        test = "tests/test_fuzz.py::test_a_mutated_config_is_a_run_or_one_line"
        command = [sys.executable, "-m", "pytest", "-q", "-n0", test]
        verdict = subprocess.run(command, cwd=ROOT, env=env, check=False)
        cases = [json.loads(line) for line in report.read_text().splitlines()] if report.exists() else []
    by_status = collections.Counter(case["status"] for case in cases)
    print(f"cases tried: {len(cases)}")
    print("exits: " + ", ".join(f"{status}: {count}" for status, count in sorted(by_status.items())))
    for field in ("command", "edit"):
        counts = collections.defaultdict(collections.Counter)
        for case in cases:
            counts[case[field]][case["status"]] += 1
        print(f"by {field}:")
        for name, statuses in sorted(counts.items()):
            print(f"  {name:16s} " + ", ".join(f"exit {s}: {n}" for s, n in sorted(statuses.items())))
    if cases:
        slowest = max(cases, key=lambda case: case["seconds"])
        print(f"slowest case: {slowest['seconds']:.2f} s ({slowest['command']} {slowest['config']}, {slowest['edit']})")
    print(f"pytest: {'passed' if verdict.returncode == 0 else 'FAILED'}")
    return verdict.returncode


if __name__ == "__main__":
    sys.exit(main(int(sys.argv[1]) if len(sys.argv) > 1 else 400))
