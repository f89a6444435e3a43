"""The README's headline claim and table, made from the published records (docs/results).

``benchmarks/publish_all.py`` calls :func:`update_readme` after it publishes the grid; by hand:

    python benchmarks/publish_readme.py            # rewrite README.md's marked blocks
    python benchmarks/publish_readme.py --check    # exit 1 where they differ from the records

Two blocks of README.md are made here, each between ``<!-- publish_all: NAME -->`` and
``<!-- /publish_all: NAME -->``: ``claim`` (Map B's claim, from its allocation.json) and
``table`` (per map: RL's episodes over the risk bound; AMARL with the shield and AMARL alone:
episodes over the bound, robot-episodes under the battery minimum, success in the last 50
episodes of each run). Everything else in the README is left as it is.
"""

from __future__ import annotations

import argparse
import csv
import gzip
import json
import re
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

#: The episodes at the end of each run that "last 50" counts.
TAIL = 50
#: Map B's robots by the paper's names.
TITLES = {"robot_0": "Runner One", "robot_1": "Runner Two", "robot_2": "Scutum One"}


def _records(folder: Path) -> list[dict[str, str]]:
    with gzip.open(folder / "episodes.csv.gz", "rt", newline="") as f:
        return list(csv.DictReader(f))


def _limits(folder: Path) -> tuple[float, float, dict]:
    alloc = json.loads((folder / "allocation.json").read_text())
    return alloc["max_risk"], alloc["min_battery_pct"], alloc


def _n(k: int) -> str:
    return f"{k:,}"


def figures(folder: Path) -> dict:
    """Per method (and RL per learner): episodes over the bound, robot-episodes under the
    minimum (with the lowest), success in the last ``TAIL`` episodes of each run."""
    bound, minimum, alloc = _limits(folder)
    episodes: dict[tuple, dict] = {}
    last: dict[tuple, int] = defaultdict(int)
    for r in _records(folder):
        key = (r["method"], r["learner"], int(r["seed"]), int(r["episode"]))
        e = episodes.setdefault(key, {"risk": float(r["team_risk"]), "ok": r["mission_success"] == "1",
                                      "battery": {}})
        e["battery"][r["robot"]] = float(r["battery_left_pct"])
        run = key[:3]
        last[run] = max(last[run], key[3])
    out: dict = {"bound": bound, "minimum": minimum, "requires_shield": alloc.get("requires_shield"),
                 "rl": {}}
    for method in ("amarl-shield", "amarl"):
        eps = {k: e for k, e in episodes.items() if k[0] == method}
        under = sorted((b, rid) for e in eps.values() for rid, b in e["battery"].items()
                       if b < minimum)
        tail = [e for k, e in eps.items() if k[3] > last[k[:3]] - TAIL]
        out[method] = {
            "over": sum(e["risk"] > bound for e in eps.values()), "episodes": len(eps),
            "under": len(under), "robot_episodes": sum(len(e["battery"]) for e in eps.values()),
            "lowest": under[0] if under else None,
            "tail_ok": sum(e["ok"] for e in tail), "tail": len(tail),
        }
    for learner in sorted({k[1] for k in episodes if k[0] == "rl"}):
        eps = [e for k, e in episodes.items() if k[0] == "rl" and k[1] == learner]
        out["rl"][learner] = sum(e["risk"] > bound for e in eps) / len(eps)
    return out


def _pct(x: float) -> str:
    return "100 %" if x == 1 else f"{100 * x:.1f} %"


def table(docs: Path) -> str:
    """The headline table of the published records in ``docs`` (docs/results)."""
    lines = ["| map | RL: episodes over the risk bound | AMARL with the shield: over the bound / "
             "robot-episodes under the battery minimum / success, last 50 | AMARL, mask only |",
             "|---|---|---|---|"]
    for name in ("C", "A", "B"):
        folder = docs / f"map_{name.lower()}"
        if not (folder / "episodes.csv.gz").is_file():
            continue
        f = figures(folder)
        rl = sorted(f["rl"].values())
        rl_cell = (_pct(rl[0]) if len(rl) == 1 or _pct(rl[0]) == _pct(rl[-1]) else
                   f"{100 * rl[0]:.1f}-{100 * rl[-1]:.1f} %") if rl else "-"
        s, m = f["amarl-shield"], f["amarl"]
        lowest = ""
        if s["lowest"] is not None and s["under"] <= 3:
            pct, rid = s["lowest"]
            lowest = f" ({TITLES.get(rid, rid) if name == 'B' else rid} at {pct:.1f} %)"
        shield = (f"{s['over']} / {_n(s['episodes'])}, {s['under']} / {_n(s['robot_episodes'])}"
                  f"{lowest}, {round(100 * s['tail_ok'] / s['tail'])} %" if s["tail"] else "-")
        if not m["episodes"]:
            mask = "-"
        elif not f["requires_shield"]:
            mask = (f"{m['over']} / {_n(m['episodes'])} over the bound, {m['under']} / "
                    f"{_n(m['robot_episodes'])} under the minimum (its mask keeps every limit)")
        else:
            mask = (f"{m['over']} / {_n(m['episodes'])} over the bound; {m['under']} / "
                    f"{_n(m['robot_episodes'])} robot-episodes "
                    f"({100 * m['under'] / m['robot_episodes']:.1f} %) under the minimum (the "
                    f"claim needs the shield); {round(100 * m['tail_ok'] / m['tail'])} % success "
                    f"in the last {TAIL} episodes ({m['tail_ok']} / {m['tail']})")
        lines.append(f"| {name} | {rl_cell} | {shield} | {mask} |")
    return "\n".join(lines)


def claim(docs: Path) -> str | None:
    """Map B's claim sentence, as its allocation states it, and where it is explained; None for
    a claim written before its sentence gave the joint figures (the README's block, written from
    them by hand, then stays)."""
    alloc = json.loads((docs / "map_b" / "allocation.json").read_text())
    c = alloc.get("claim") or {}
    if "joint" not in c:
        return None
    sentence = c["sentence"]
    caveat = ("" if "energy_factor_samples" in c else ", including an independence the energy "
              "factors assume and the calibration does not ensure")
    return (f"for example on Map B: *{sentence[0].lower() + sentence[1:]}* "
            f"([docs/assurance.md](docs/assurance.md) says how it is made and what it "
            f"assumes{caveat}).")


BLOCK = re.compile(r"(<!-- publish_all: (\w+) -->)(.*?)(<!-- /publish_all: \2 -->)", re.S)


def render(text: str, docs: Path) -> str:
    """``text`` (the README) with its marked blocks made from the records in ``docs``."""
    makers = {"claim": lambda: claim(docs), "table": lambda: "\n" + table(docs) + "\n"}

    def sub(m: re.Match) -> str:
        if m.group(2) not in makers:
            raise ValueError(f"README.md: unknown block <!-- publish_all: {m.group(2)} --> "
                             f"(known: {', '.join(makers)})")
        made = makers[m.group(2)]()
        return m.group(0) if made is None else m.group(1) + made + m.group(4)

    return BLOCK.sub(sub, text)


def update_readme(readme: Path, docs: Path) -> bool:
    """Rewrite the README's marked blocks; whether anything changed."""
    text = readme.read_text()
    new = render(text, docs)
    if new != text:
        readme.write_text(new)
    return new != text


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--readme", default=str(ROOT / "README.md"))
    ap.add_argument("--records", default=str(ROOT / "docs" / "results"))
    ap.add_argument("--check", action="store_true", help="exit 1 where the blocks differ")
    args = ap.parse_args(argv)
    readme, docs = Path(args.readme), Path(args.records)
    if args.check:
        text = readme.read_text()
        if render(text, docs) != text:
            print(f"{readme}: its marked blocks differ from the records in {docs}",
                  file=sys.stderr)
            return 1
        print(f"{readme}: its marked blocks agree with the records in {docs}")
        return 0
    print(f"{readme}: {'rewritten' if update_readme(readme, docs) else 'unchanged'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
