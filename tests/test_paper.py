"""The whole-paper report: built from the records alone, published, and checked."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from html.parser import HTMLParser
from pathlib import Path

import pytest

from amarl_sim.experiments import claims, paper, records
from amarl_sim.experiments.html_page import to_html
from amarl_sim.experiments.train import CSV_FIELDS

ALLOCATION = {
    "max_risk": 0.1, "min_battery_pct": 30.0, "completed_team_risk": 0.05,
    "requires_shield": False, "claim": {"sentence": "With 95% confidence, ..."},
    "robots": [
        {"robot_id": "robot_0", "robot_type": "runner", "points": ["p1"], "battery_left_pct": 60.0,
         "completed_risk": 0.02, "mask_risk": 0.03, "mask_energy_pct": 50.0},
        {"robot_id": "robot_1", "robot_type": "runner", "points": ["p2"], "battery_left_pct": 62.0,
         "completed_risk": 0.03, "mask_risk": 0.04, "mask_energy_pct": 45.0},
    ],
}


def _write_run(folder: Path, method: str, learner: str, seed: int, episodes: int) -> None:
    """A run's episodes.csv: RL over the bound every other episode and successful from
    episode 3; AMARL at 0.05 and successful from episode 1 (seed 1: from episode 2)."""
    run = folder / "runs" / f"C__{method}__{learner}__seed{seed}"
    run.mkdir(parents=True)
    with (run / "episodes.csv").open("w", newline="") as f:
        w = csv.DictWriter(f, CSV_FIELDS, extrasaction="ignore")
        w.writeheader()
        for ep in range(episodes):
            rl = method == "rl"
            ok = ep >= (2 if rl else seed)
            risk = (0.15 if ep % 2 == 0 else 0.08) if rl else 0.05
            for rid in ("robot_0", "robot_1"):
                battery = (40.0 if rl else 60.0) + seed
                w.writerow({
                    "episode": ep, "robot": rid, "robot_type": "runner", "success": int(ok),
                    "mission_success": int(ok), "outcome": "success" if ok else "failure",
                    "failure": "", "risk": risk / 2, "team_risk": risk,
                    "battery_left_pct": battery, "battery_category": "Efficient" if ok else "Failed",
                })


@pytest.fixture
def paper_folder(tmp_path: Path) -> Path:
    folder = tmp_path / "paper" / "map_c"
    for method in ("rl", "amarl"):
        for seed in (0, 1):
            _write_run(folder, method, "iql", seed, 60)
    (folder / "synthesis").mkdir()
    (folder / "synthesis" / "allocation.json").write_text(json.dumps(ALLOCATION))
    return tmp_path / "paper"


def test_figures_and_claims_come_from_the_records(paper_folder: Path) -> None:
    first = records.bundle(paper_folder / "map_c").read_bytes()
    assert records.bundle(paper_folder / "map_c").read_bytes() == first  # deterministic bytes
    fig = claims.map_figures(paper_folder / "map_c")
    rl, amarl = fig["rows"][("iql", "rl")], fig["rows"][("iql", "amarl")]
    assert rl["risk_over"]["k"] == 60 and rl["risk_over"]["n"] == 120  # every other episode
    assert amarl["risk_over"]["k"] == 0 and amarl["highest_team_risk"] == 0.05
    assert rl["first_success"]["mean"] == 3.0 and amarl["first_success"]["mean"] == 1.5
    # Meeting every requirement: RL's first success (episode 3) is over the bound, episode 4 not.
    assert rl["first_compliant"]["mean"] == 4.0 and amarl["first_compliant"]["mean"] == 1.5
    assert rl["compliant_last"]["mean"] == 0.5 and amarl["compliant_last"]["mean"] == 1.0
    # A mean over two seeds (61 and 60 % for AMARL): the t interval's half-width is 12.71 x SE.
    assert amarl["battery_last"]["mean"] == pytest.approx(60.5)
    assert amarl["battery_last"]["hi"] - 60.5 == pytest.approx(12.706 * 0.5, rel=1e-3)
    verdicts = {c["claim"]: c["verdict"] for c in claims.claims(fig)}
    assert verdicts == {
        "AMARL meets the risk bound in every episode, RL often does not": "holds",
        "AMARL finds a successful policy sooner": "holds",
        "battery is conserved as well or better": "holds",
        "AMARL meets every functional and safety requirement": "holds",
    }


def test_publish_then_check(paper_folder: Path, tmp_path: Path) -> None:
    docs = tmp_path / "docs" / "results"
    page = paper.publish(paper_folder, docs)
    assert page == tmp_path / "docs" / "results.md"
    assert (docs / "map_c" / "episodes.csv.gz").exists() and (docs / "map_c" / "risk.png").exists()
    text = page.read_text()
    assert "![risk](results/map_c/risk.png)" in text and "| Independent-Q | RL |" in text
    assert paper.check(docs, page) == []
    page.write_text(text.replace("60 / 120", "59 / 120"))
    diffs = paper.check(docs, page)
    assert len(diffs) == 1 and "59 / 120" in diffs[0]
    # The CLI: exit 1 and the differing line; exit 0 once the page is what the records say.
    cmd = [sys.executable, "-m", "amarl_sim.cli", "report", str(docs), "--check", str(docs)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 1 and "59 / 120" in r.stderr
    page.write_text(text)
    assert subprocess.run(cmd, capture_output=True, text=True).returncode == 0


def test_a_published_page_names_the_plant_model_and_commit_of_its_records(
    paper_folder: Path, tmp_path: Path
) -> None:
    docs = tmp_path / "docs" / "results"
    (paper_folder / "provenance.json").write_text(json.dumps(
        {"plant_model": 7, "commit": "abc1234", "code_version": "0123456789ab"}))
    page = paper.publish(paper_folder, docs)
    assert ("The records come from plant model 7, made at commit abc1234 (code version "
            "0123456789ab of the sources they depend on") in page.read_text()
    assert paper.check(docs, page) == []
    # Records published without one (before it, or by hand) leave no sentence of others.
    (paper_folder / "provenance.json").unlink()
    assert "plant model" not in paper.publish(paper_folder, docs).read_text()
    assert not (docs / "provenance.json").exists()


def test_report_html_stands_alone(paper_folder: Path) -> None:
    md = paper.write_report(paper_folder)
    html = (paper_folder / "report.html").read_text()
    assert md.exists() and "data:image/png;base64," in html and "<table>" in html


class _Page(HTMLParser):
    """The parts of an HTML page a reader sees as code, tables and figures."""

    def __init__(self) -> None:
        super().__init__()
        self.open: list[str] = []
        self.code_blocks: list[str] = []  # the text of each <pre><code>
        self.header_cells: list[str] = []
        self.cells: list[str] = []
        self.images: list[str] = []

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        self.open.append(tag)
        if self.open[-2:] == ["pre", "code"]:
            self.code_blocks.append("")
        elif tag in ("th", "td"):
            (self.header_cells if tag == "th" else self.cells).append("")
        elif tag == "img":
            self.images.append(dict(attrs).get("src") or "")
            self.open.pop()  # a void element: no end tag

    def handle_endtag(self, tag: str) -> None:
        while self.open and self.open.pop() != tag:
            pass

    def handle_data(self, data: str) -> None:
        if self.open[-2:] == ["pre", "code"]:
            self.code_blocks[-1] += data
        elif "th" in self.open:
            self.header_cells[-1] += data
        elif "td" in self.open:
            self.cells[-1] += data


def test_report_html_renders_code_tables_and_figures(paper_folder: Path) -> None:
    """The page's fenced block of commands is one <pre><code> (not a backtick and loose
    paragraphs), its tables are tables with header cells, its figures are embedded."""
    paper.write_report(paper_folder)
    text = (paper_folder / "report.html").read_text()
    page = _Page()
    page.feed(text)
    assert page.code_blocks == [
        "amarl paper --seeds 5 --workers 2 --out runs/paper\n"
        "amarl report runs/paper --publish docs/results      # this page and its records\n"
        "amarl report docs/results --check docs/results      # every number recomputed\n"
    ]
    assert "```" not in text
    assert "robot" in page.header_cells and "learner" in page.header_cells
    assert "Independent-Q" in page.cells and "robot_0" in page.cells
    assert len(page.images) == 2 and all(
        s.startswith("data:image/png;base64,iVBORw0KGgo") for s in page.images)  # PNG bytes
    assert "<em>meets every requirement</em>" in text and "<code>allocation.json</code>" in text


def test_report_html_escapes_text_and_keeps_a_missing_figure_named(tmp_path: Path) -> None:
    text = to_html("# A <b> title\n\n![risk](map_x/risk.png)\n", tmp_path)
    assert "<h1>A &lt;b&gt; title</h1>" in text and 'src="map_x/risk.png"' in text


def test_the_published_results_agree_with_their_records() -> None:
    docs = Path(__file__).resolve().parents[1] / "docs" / "results"
    if not (docs / "map_c" / "episodes.csv.gz").exists():
        pytest.fail("docs/results holds no published records (amarl report ... --publish)")
    assert paper.check(docs, docs.with_suffix(".md")) == []


def test_a_grid_without_amarl_has_a_report(tmp_path: Path) -> None:
    """RL alone: no synthesis ran, so no allocation; the limits are the world's mission, the
    claims that compare RL with AMARL are not tested, and the grid described is the folder's."""
    folder = tmp_path / "paper" / "map_c"
    _write_run(folder, "rl", "iql", 0, 4)
    md = paper.write_report(tmp_path / "paper").read_text()
    assert "No AMARL run in this folder" in md and "Risk bound 0.1, battery minimum 30 %" in md
    assert "smaller grid than the paper's" in md and "Independent-Q as RL (seed 0, 4 episodes" in md
    assert "seeds 0-4, 200 episodes each, learning included" not in md
    assert "success, last 4 |" in md and "last 50" not in md  # the tail these runs have
    verdicts = [c["verdict"] for c in claims.claims(claims.map_figures(folder))]
    assert verdicts == [claims.NOT_TESTED] * 4
    assert (tmp_path / "paper" / "map_c" / "risk.png").exists()


def test_shield_runs_alone_do_not_make_amarl_hold(paper_folder: Path) -> None:
    """AMARL's claim is not carried by shield runs: RL and AMARL + shield only."""
    import shutil

    for seed in (0, 1):
        run = paper_folder / "map_c" / "runs" / f"C__amarl__iql__seed{seed}"
        shutil.move(run, run.with_name(f"C__amarl-shield__iql__seed{seed}"))
    records.bundle(paper_folder / "map_c")
    verdicts = {c["claim"]: c["verdict"] for c in claims.claims(claims.map_figures(paper_folder / "map_c"))}
    assert verdicts["AMARL meets the risk bound in every episode, RL often does not"] == (
        "holds only with the shield")
    assert verdicts["AMARL finds a successful policy sooner"] == claims.NOT_TESTED


def test_report_errors_and_check_of_a_run(paper_folder: Path, tmp_path: Path) -> None:
    from amarl_sim.util.errors import ConfigError

    docs = tmp_path / "docs" / "results"
    paper.publish(paper_folder, docs)
    # A run of one's own checked against the published page: the page it gives again.
    assert paper.check(paper_folder, docs.with_suffix(".md")) == []
    with pytest.raises(ConfigError, match="no such page"):
        paper.check(docs, tmp_path / "elsewhere.md")
    (tmp_path / "afile").write_text("")
    with pytest.raises(ConfigError, match="existing file"):
        paper.publish(paper_folder, tmp_path / "afile")
    # The CLI reads the folder it is given: records that differ from the page fail the check.
    other = tmp_path / "other" / "map_c"
    _write_run(other, "rl", "iql", 0, 60)
    cmd = [sys.executable, "-m", "amarl_sim.cli", "report", str(other.parent), "--check", str(docs)]
    r = subprocess.run(cmd, capture_output=True, text=True)
    assert r.returncode == 1 and "differs from what the records in" in r.stderr
    both = [*cmd[:5], str(docs), "--check", str(docs), "--publish", str(tmp_path / "p")]
    r = subprocess.run(both, capture_output=True, text=True)
    assert r.returncode == 2 and "not allowed with" in r.stderr and not (tmp_path / "p").exists()


def test_a_grid_summary_says_which_runs_left_its_allocation(tmp_path: Path) -> None:
    from amarl_sim.experiments.report import _resynthesis_lines

    assert _resynthesis_lines(tmp_path) == []
    run = tmp_path / "runs" / "B__amarl__iql__seed0"
    run.mkdir(parents=True)
    (run / "allocations.jsonl").write_text('{"episode": 60}\n{"episode": 61}\n')
    (tmp_path / "runs" / "B__amarl__iql__seed1").mkdir()
    (line,) = [x for x in _resynthesis_lines(tmp_path) if x]
    assert "1 run(s)" in line and "B__amarl__iql__seed0 (2)" in line and "seed1" not in line


