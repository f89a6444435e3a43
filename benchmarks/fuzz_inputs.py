"""The long version of the world and fleet fuzz test: many more random mutations, fresh seeds.

Runs ``tests/test_fuzz_inputs.py`` (the suite runs it with 40 fixed examples per test) with
``--examples`` examples per test drawn from ``--seed``: every mutated bundled world and fleet
file must load as a valid world or stop with a ConfigError naming a field, each within the
test's time limit. Reports the outcome and Hypothesis's statistics (runtimes per example) in
``benchmarks/results/fuzz_inputs.md`` (and ``.json``).

    python benchmarks/fuzz_inputs.py                    # 1,500 examples per test, about 2 minutes
    python benchmarks/fuzz_inputs.py --examples 200 --seed 7
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"


def git(*args: str) -> str:
    proc = subprocess.run(["git", *args], cwd=ROOT, capture_output=True, text=True, check=False)
    return proc.stdout.strip()


def run(examples: int, seed: int) -> dict:
    env = {**os.environ, "AMARL_FUZZ_EXAMPLES": str(examples), "AMARL_FUZZ_RANDOM": "1"}
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider",
           "tests/test_fuzz_inputs.py", "-k", "fuzzed", f"--hypothesis-seed={seed}",
           "--hypothesis-show-statistics"]
    load = list(os.getloadavg())
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, check=False)
    return {
        "command": f"python benchmarks/fuzz_inputs.py --examples {examples} --seed {seed}",
        "examples_per_test": examples,
        "seed": seed,
        "passed": proc.returncode == 0,
        "wall_s": round(time.perf_counter() - t0, 1),
        "output": proc.stdout[-6000:],
        "machine": {
            "python": platform.python_version(),
            "cores": os.cpu_count(),
            "load_average_at_start": load,
        },
        "commit": git("rev-parse", "--short", "HEAD"),
    }


def render(res: dict) -> str:
    m = res["machine"]
    verdict = "every example passed" if res["passed"] else "FAILED (see the output)"
    return "\n".join([
        "# Fuzzed world and fleet files",
        "",
        f"`{res['command']}` — Python {m['python']}, {m['cores']} CPUs, load average at start "
        f"{m['load_average_at_start'][0]:.2f}; commit {res['commit']}.",
        "",
        f"{res['examples_per_test']:,} random mutations of the bundled files per test (worlds C, "
        f"A and B; the fleet), seed {res['seed']}: {verdict}, in {res['wall_s']:.0f} s. "
        "Each example is a valid world or a ConfigError naming a field, within 10 s.",
        "",
        "```",
        res["output"].strip(),
        "```",
        "",
    ])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=1500, help="examples per test")
    ap.add_argument("--seed", type=int, default=None, help="Hypothesis seed (default: random)")
    ap.add_argument(
        "--out", default=str(RESULTS / "fuzz_inputs"), help="output files STEM.md/.json"
    )
    args = ap.parse_args()
    seed = args.seed if args.seed is not None else random.SystemRandom().randrange(2**32)
    res = run(args.examples, seed)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    out.with_suffix(".md").write_text(render(res))
    print(render(res))
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
