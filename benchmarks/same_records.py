"""Does a grid run (all of the paper or a part of it) make the published records again?

The whole paper takes hours; a change that must keep the records (a change of layout, a faster
loop) is checked on a part of it, for example every learner and method of every map at seed 0:

    amarl paper --seeds 1 --workers 2 --out runs/same
    python benchmarks/same_records.py runs/same --against docs/results

For each map folder of the run, each of its runs (learner, method, seed) is bundled as
``amarl report --publish`` bundles a map (``experiments.records.bundle``: the same columns) and
its rows compared with the published rows of that learner, method and seed, field for field.
Exit code 0 when every run's rows are the same, 1 otherwise; the published folder's runs that
this run does not have are counted, not compared.
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict
from pathlib import Path

from amarl_sim.experiments.records import bundle, read_bundle


def _by_run(rows: list[dict[str, str]]) -> dict[tuple[str, str, str], list[dict[str, str]]]:
    runs: dict[tuple[str, str, str], list[dict[str, str]]] = defaultdict(list)
    for row in rows:
        runs[(row["learner"], row["method"], row["seed"])].append(row)
    return runs


def compare(folder: Path, published: Path) -> tuple[list[str], bool]:
    """Lines of the comparison, and whether every run of ``folder`` matched."""
    lines, same = [], True
    maps = sorted(p for p in folder.glob("map_*") if (p / "runs").is_dir())
    if not maps:
        raise SystemExit(f"{folder}: no map_*/runs/ (not an amarl paper or reproduce folder)")
    for mine in maps:
        pub = published / mine.name / "episodes.csv.gz"
        if not pub.is_file():
            lines.append(f"- {mine.name}: no published records at {pub}")
            same = False
            continue
        theirs = _by_run(read_bundle(pub))
        # bundle() writes <map>/episodes.csv.gz: read it back and leave the run folder as it was.
        target = mine / "episodes.csv.gz"
        before = target.read_bytes() if target.exists() else None
        ours = _by_run(read_bundle(bundle(mine)))
        if before is None:
            target.unlink()
        else:
            target.write_bytes(before)
        for key in sorted(ours):
            rows, ref = ours[key], theirs.get(key)
            name = "/".join(key)
            if ref is None:
                lines.append(f"- {mine.name} {name}: not in the published records")
                same = False
            elif rows == ref:
                lines.append(f"- {mine.name} {name}: the same ({len(rows):,} rows)")
            else:
                differ = sum(a != b for a, b in zip(rows, ref, strict=False))
                differ += abs(len(rows) - len(ref))
                first = next((i for i, (a, b) in enumerate(zip(rows, ref, strict=False)) if a != b),
                             min(len(rows), len(ref)))
                lines.append(f"- {mine.name} {name}: DIFFERENT, {differ} of {len(ref):,} rows "
                             f"(first at row {first})")
                same = False
        left = len(set(theirs) - set(ours))
        lines.append(f"  ({mine.name}: {len(ours)} runs compared, {left} published runs not in this run)")
    return lines, same


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("folder", type=Path, help="an amarl paper (or reproduce parent) folder")
    ap.add_argument("--against", type=Path, default=Path("docs/results"),
                    help="the published records (default docs/results)")
    args = ap.parse_args(argv)
    lines, same = compare(args.folder, args.against)
    print("\n".join(lines))
    print("every run the same as published" if same else "SOME RUNS DIFFER from the published records")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
