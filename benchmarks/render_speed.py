"""How many video frames per second the recorder makes, per view, renderer and shadow map.

The scene is Map C built by ``PlantSim`` with three robots driving (a runner, a runner and a
scutum from the depot, wheels at different speeds). A frame is one ``VideoRecorder.capture``
(render, HUD, labels, trails, the frame handed to the H.264 encoder, which runs in a process of
its own) with a ``HudState`` of the three robots, each camera panel 640x480; between frames the
physics steps 3 times (0.1 s). Beside it, the bare ``getCameraImage`` of the overview camera
(``camera``), which is the renderer's share. Each case (view x renderer x eglRenderer's shadow
map on or off) runs ``--frames`` frames, cases alternate, ``--reps`` times; medians reported.
The shadow map is eglRenderer's 4096 x 4096 pass before every image
(``amarl_sim.render.egl_shadows``): TinyRenderer draws without shadows here.

    python benchmarks/render_speed.py               # 5 repetitions x 40 frames, ~3 min
    python benchmarks/render_speed.py --reps 3 --views overview

Results go to ``benchmarks/results/render_speed.md`` (and ``.json``).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from amarl_sim.assets import fleet_file_path, world_path  # noqa: E402
from amarl_sim.fleet import load_robot_types  # noqa: E402
from amarl_sim.render import HudState, RobotState, VideoRecorder  # noqa: E402
from amarl_sim.sim.physics import PlantSim  # noqa: E402
from amarl_sim.world import load_world  # noqa: E402

sys.path.insert(0, str(ROOT / "benchmarks"))
from _common import cpu_model, write_results  # noqa: E402
from speed import code_state  # noqa: E402

TARGET_FPS = 30.0
ROBOTS = ("runner", "runner", "scutum")


def time_case(view: str, use_egl: bool, shadows: bool, frames: int, out_dir: Path) -> dict:
    """Frames per second of ``capture`` and of the bare overview image, in one fresh client."""
    world = load_world(world_path("C"))
    types = load_robot_types(fleet_file_path())
    sim = PlantSim(world)
    try:
        for k, name in enumerate(ROBOTS):
            sim.add_robot(f"r{k}", types[name], world.depot.at[0] + k - 1, world.depot.at[1], 0.0)
            sim.set_wheels(f"r{k}", 5.0, 4.5 + k)
        out = out_dir / f"{view}_{use_egl}_{shadows}.mp4"
        with VideoRecorder(sim.client, world, out, use_egl=use_egl, view=view,
                           shadows=shadows) as rec:
            capture = camera = 0.0
            for i in range(2 * frames + 2):
                for _ in range(3):
                    sim.step()
                robots = tuple(
                    RobotState(
                        f"r{k}", n, 90.0, 0.01, "travel", "p1", "depot", sim.pose(f"r{k}")[:2]
                    )
                    for k, n in enumerate(ROBOTS)
                )
                state = HudState(
                    sim.steps / 30,
                    robots,
                    world.mission.max_risk,
                    world.mission.min_battery_pct,
                    world.name,
                )
                t0 = time.perf_counter()
                if i % 2:
                    rec._camera_image(rec.view_matrix, rec.projection_matrix, False)
                else:
                    rec.capture(state)
                dt = time.perf_counter() - t0
                if i >= 2:  # the first frame of each kind starts the encoder and warms the caches
                    if i % 2:
                        camera += dt
                    else:
                        capture += dt
            renderer, shadow_map = str(rec.renderer), rec.shadow_map
        return {"view": view, "renderer": renderer, "shadow_map": shadow_map,
                "capture_fps": frames / capture, "camera_fps": frames / camera}
    finally:
        sim.close()


def run(views: list[str], reps: int, frames: int) -> dict:
    cases = [(v, True, False) for v in views] + [(v, True, True) for v in views]
    cases += [(v, False, False) for v in views]
    samples: dict[str, list[dict]] = {}
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(reps):
            for view, use_egl, shadows in cases:
                r = time_case(view, use_egl, shadows, frames, Path(tmp))
                key = f"{r['view']}|{r['renderer']}|{r['shadow_map']}"
                samples.setdefault(key, []).append(r)
                print(f"rep {rep + 1}/{reps} {key}: capture {r['capture_fps']:.1f} frames/s, "
                      f"camera {r['camera_fps']:.1f}", file=sys.stderr, flush=True)
    rows = []
    for key, rs in samples.items():
        view, renderer, shadow_map = key.split("|")
        rows.append({
            "view": view, "renderer": renderer, "shadow_map": shadow_map == "True",
            "capture_fps_median": statistics.median(r["capture_fps"] for r in rs),
            "camera_fps_median": statistics.median(r["camera_fps"] for r in rs),
            "capture_fps": [round(r["capture_fps"], 2) for r in rs],
            "camera_fps": [round(r["camera_fps"], 2) for r in rs],
        })
    return {
        "machine": {"python": platform.python_version(), "cpu": cpu_model(),
                    "cores": os.cpu_count(), "load_before": load_before,
                    "load_after": os.getloadavg()},
        "code": code_state(), "reps": reps, "frames": frames, "panel": [640, 480],
        "target_fps": TARGET_FPS, "rows": rows,
        "command": f"python benchmarks/render_speed.py --reps {reps} --frames {frames} "
                   f"--views {','.join(views)}",
    }


def report(res: dict) -> str:
    m = res["machine"]
    lines = [
        "# Video frames per second",
        "",
        f"`{res['command']}` — Map C, three robots driving, each camera panel 640x480, a HUD of "
        f"three robots; commit {res['code']['commit']}. Python {m['python']}, {m['cpu']}, "
        f"{m['cores']} cores; load average (1, 5, 15 min) "
        f"{', '.join(f'{x:.2f}' for x in m['load_before'])} at the start and "
        f"{', '.join(f'{x:.2f}' for x in m['load_after'])} at the end. Medians of "
        f"{res['reps']} repetitions of {res['frames']} frames; cases alternate.",
        "",
        "`capture`: a whole frame (render, HUD, labels, trails, handed to the H.264 encoder). "
        "`camera`: the bare overview `getCameraImage`, the renderer's share. Shadow map: "
        "eglRenderer's 4096 x 4096 pass before every image (`amarl_sim.render.egl_shadows`; off "
        "by default, `VideoRecorder(shadows=True)` keeps it). The target, 30 frames/s at "
        "640x480 with EGL, is for one panel; `both` renders two 640x480 images a frame.",
        "",
        "| view | renderer | shadow map | capture frames/s | camera frames/s | target |",
        "|---|---|---|---|---|---|",
    ]
    for r in sorted(res["rows"], key=lambda r: (r["view"], r["renderer"], r["shadow_map"])):
        target = ""
        if r["renderer"] == "egl" and not r["shadow_map"] and r["view"] != "both":
            ok = r["capture_fps_median"] >= res["target_fps"]
            target = f">= {res['target_fps']:g} ({'met' if ok else 'NOT met'})"
        lines.append(
            f"| {r['view']} | {r['renderer']} | {'on' if r['shadow_map'] else 'off'} | "
            f"**{r['capture_fps_median']:.1f}** | {r['camera_fps_median']:.1f} | {target} |"
        )
    lines += ["", "Samples (frames/s, capture | camera):", ""]
    for r in res["rows"]:
        lines.append(f"- {r['view']}, {r['renderer']}, shadow map {'on' if r['shadow_map'] else 'off'}: "
                     f"{r['capture_fps']} | {r['camera_fps']}")
    return "\n".join(lines) + "\n"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--reps", type=int, default=5, help="repetitions (medians reported)")
    ap.add_argument("--frames", type=int, default=40, help="frames per case and repetition")
    ap.add_argument("--views", default="overview,topdown,both", help="views to time")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results" / "render_speed"),
                    help="output files STEM.md and STEM.json")
    args = ap.parse_args()
    res = run(args.views.split(","), args.reps, args.frames)
    write_results(args.out, res, report(res), indent=2)


if __name__ == "__main__":
    main()
