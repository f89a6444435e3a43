"""How long ``amarl synth`` takes as a user runs it, with its option paths and table cached.

For each map, ``amarl synth <map> --fleet <its fleet> --out <tmp>`` runs as a whole process
(interpreter start, imports, planning, calibration and the synthesis read from the cache,
selection, outputs and the figure; Map E's by the compositional method): once to warm the
cache (cold on a fresh cache: minutes, not counted),
then ``--reps`` counted runs; medians and every sample reported. ``--cache DIR`` uses that
cache (default: ``$AMARL_CACHE_DIR`` or ``~/.cache/amarl_sim``, as the CLI does).

    python benchmarks/synth_cached.py                 # Maps C, A, B, 5 runs each
    python benchmarks/synth_cached.py --maps B --reps 9
    python benchmarks/synth_cached.py --maps B,E --out benchmarks/results/synth_cached_e

Results go to ``benchmarks/results/synth_cached.md`` (and ``.json``). The targets: ``amarl
synth B`` cached <= 5 s (issue "The guarantee reaches the physics"), ``amarl synth E`` cached
<= 10 s (the facility-scale issue).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import cpu_model  # noqa: E402
from speed import code_state  # noqa: E402

FLEETS = {"C": "runner,runner", "A": "runner,runner", "B": "runner,runner,scutum",
          "E": "runner,runner,runner,runner,scutum,scutum"}
#: Map E's grid settings (experiments/map_e.yaml): the compositional synthesis, which its six
#: robots and 24 points need (docs/scale.md), on the targeted calibration's table: the command
#: whose table a user's cache holds.
SETTINGS = {"E": "experiments/map_e.yaml"}


def grid_flags(world: str) -> list[str]:
    """``amarl synth``'s flags for the synthesis method and calibration of ``world``'s grid
    settings file (none for a map without one)."""
    if world not in SETTINGS:
        return []
    from amarl_sim.experiments.reproduce import load_config

    grid = load_config(ROOT / SETTINGS[world])
    flags = ["--encoding", grid.encoding]
    if grid.calibration_mode == "targeted":
        flags += ["--calibration", "targeted", "--near-legs", str(grid.near_legs)]
    return flags
#: Targets: Map B's (issue "The guarantee reaches the physics"), Map E's (the facility-scale
#: issue: cached within 10 s).
TARGET_S = {"B": 5.0, "E": 10.0}


def time_synth(world: str, out: Path, env: dict[str, str]) -> float:
    cmd = [sys.executable, "-m", "amarl_sim.cli", "synth", world, "--fleet", FLEETS[world],
           "--out", str(out)]
    cmd += grid_flags(world)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        sys.exit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--maps", default="C,A,B", help="maps to time")
    ap.add_argument("--reps", type=int, default=5, help="counted runs per map")
    ap.add_argument("--cache", default=None, help="the cache folder (default: the CLI's)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "synth_cached"),
                    help="output files STEM.md and STEM.json")
    args = ap.parse_args()
    env = dict(os.environ)
    if args.cache:
        env["AMARL_CACHE_DIR"] = args.cache
    load_before = os.getloadavg()
    rows = []
    with tempfile.TemporaryDirectory(prefix="amarl_synth_") as tmp:
        for world in args.maps.split(","):
            warm = time_synth(world, Path(tmp) / world, env)
            samples = [time_synth(world, Path(tmp) / world, env) for _ in range(args.reps)]
            rows.append({"map": world, "fleet": FLEETS[world], "warm_up_s": round(warm, 2),
                         "median_s": statistics.median(samples),
                         "samples_s": [round(s, 3) for s in samples],
                         "target_s": TARGET_S.get(world)})
            print(f"{world}: median {rows[-1]['median_s']:.2f} s of {samples}", file=sys.stderr)
    res = {"command": "python benchmarks/synth_cached.py " + " ".join(sys.argv[1:]),
           "machine": {"python": platform.python_version(), "cpu": cpu_model(),
                       "cores": os.cpu_count(), "load_before": load_before,
                       "load_after": os.getloadavg()},
           "code": code_state(), "rows": rows}
    m = res["machine"]
    lines = [
        "# `amarl synth`, cached, as a whole process",
        "",
        f"`{res['command'].strip()}` — commit {res['code']['commit']}. Python {m['python']}, "
        f"{m['cpu']}, {m['cores']} cores; load average (1, 5, 15 min) "
        f"{', '.join(f'{x:.2f}' for x in m['load_before'])} at the start and "
        f"{', '.join(f'{x:.2f}' for x in m['load_after'])} at the end. Each run is "
        "`amarl synth <map> --fleet <fleet> --out <tmp>` (Map E's with `--encoding "
        "compositional --calibration targeted --near-legs 3`) in a new interpreter, after one "
        "warm-up run; the option paths, the "
        "team calibration, its table and the synthesis made on it come from the cache.",
        "",
        "| map | fleet | median s | samples s | target |",
        "|---|---|---|---|---|",
    ]
    for r in rows:
        target = ""
        if r["target_s"] is not None:
            ok = r["median_s"] <= r["target_s"]
            target = f"<= {r['target_s']:g} s ({'met' if ok else 'NOT met'})"
        lines.append(f"| {r['map']} | `{r['fleet']}` | **{r['median_s']:.2f}** | "
                     f"{', '.join(f'{s:.2f}' for s in r['samples_s'])} | {target} |")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps(res, indent=2) + "\n")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
