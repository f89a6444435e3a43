"""Rendering: the top-down PNG and the off-screen mission video (both renderers, H.264, HUD)."""

from __future__ import annotations

import json
import subprocess

import cv2
import imageio_ffmpeg
import numpy as np
import pybullet as p
import pytest

from amarl_sim.assets import world_path
from amarl_sim.planning.options import OptionPaths
from amarl_sim.render import HudState, Renderer, RobotState, VideoRecorder, draw_world
from amarl_sim.render.hud import ROBOT_BGR, draw_hud, hud_height, mission_state
from amarl_sim.world import load_world

WALL_RGBA = (0.3, 0.3, 0.35, 1.0)


@pytest.fixture(scope="module")
def world_c():
    return load_world(world_path("C"))


def _scene(world, client: int) -> None:
    """A plant like the simulator's: a plane and one static body per wall box."""
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    p.createMultiBody(0, p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client),
                      physicsClientId=client)
    h = world.wall_height_m
    for b in world.wall_boxes():
        half = [b.length_m / 2, b.thickness_m / 2, h / 2]
        p.createMultiBody(
            0, p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client),
            p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=WALL_RGBA,
                                physicsClientId=client),
            [b.cx, b.cy, h / 2], p.getQuaternionFromEuler([0, 0, b.yaw_rad]),
            physicsClientId=client,
        )


def _drop_box(client: int) -> int:
    """A tumbling box thrown at the corridor wall, so that contacts matter."""
    half = [0.2, 0.15, 0.1]
    box = p.createMultiBody(
        2.0, p.createCollisionShape(p.GEOM_BOX, halfExtents=half, physicsClientId=client),
        p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=(0.9, 0.6, 0.1, 1),
                            physicsClientId=client),
        [10.0, 6.6, 0.8], p.getQuaternionFromEuler([0.4, 0.3, 0.2]), physicsClientId=client,
    )
    p.resetBaseVelocity(box, [0.3, 1.5, 0.0], [2.0, -1.0, 3.0], physicsClientId=client)
    return box


# -- top-down picture ---------------------------------------------------------------------------


def test_draw_world_writes_a_readable_detailed_png(world_c, tmp_path):
    # Hand-made option paths, so that the test does not plan with OMPL.
    loc = world_c.locations
    straight = {(a, b): (loc[a].at, loc[b].at) for a in loc for b in loc if a != b}
    paths = {"runner": OptionPaths(0.4, straight, "test"), "scutum": OptionPaths(0.44, {}, "t")}
    traj = {"runner_0": [(10.0, 6.0), (6.0, 6.0), (3.0, 7.0), (6.0, 10.0)],
            "scutum_1": [(10.0, 6.0, 0.0), (14.0, 6.0, 0.1)]}
    out = draw_world(world_c, tmp_path / "sub" / "map_c.png", paths, traj, dpi=60)
    assert out == tmp_path / "sub" / "map_c.png"
    img = cv2.imread(str(out))
    assert img is not None and img.ndim == 3
    assert img.shape[1] == 11 * 60  # 11 inches wide
    assert 5 * 60 <= img.shape[0] <= 16 * 60
    colours = np.unique(img.reshape(-1, 3) // 8, axis=0)
    assert len(colours) > 500  # heat map, walls, text: far from blank
    b, g, r = (img[..., k].astype(int) for k in range(3))
    red = (r > 180) & (g < 60) & (b < 60)
    assert red.sum() > 4 * 20  # four patrol-point diamonds
    dark = (r < 60) & (g < 60) & (b < 60)
    assert dark.mean() > 0.01  # walls and sources


def test_source_labels_keep_clear_of_patrol_points():
    """On Map B, reactor_loop's label went down-left of the source, over p4 and its name."""
    from amarl_sim.render.topdown import _label_offset, _source_label_offset

    world = load_world(world_path("B"), check_reachability=False)
    source = next(s for s in world.sources if s.name == "reactor_loop")
    assert _label_offset(source.at, world)[:2] == (-8.0, -6.0)  # towards the centre: over p4
    assert _source_label_offset(source.at, world)[:2] == (-8.0, 6.0)  # above it instead
    for s in world.sources:  # and no label leaves the plant
        dx, _, _, _ = _source_label_offset(s.at, world)
        assert dx < 0 if s.at[0] > 0.8 * world.bounds[2] else True


def test_draw_world_without_sources_or_paths(world_c, tmp_path):
    from dataclasses import replace

    cold = replace(world_c, sources=())
    img = cv2.imread(str(draw_world(cold, tmp_path / "cold.png", dpi=50)))
    assert img is not None and img.shape[1] == 11 * 50
    with pytest.raises(ValueError, match="scutum_1"):
        draw_world(cold, tmp_path / "bad.png", trajectories={"scutum_1": [1.0, 2.0]}, dpi=50)


# -- video ----------------------------------------------------------------------------------------


@pytest.mark.parametrize("use_egl", [True, False], ids=["default", "tiny"])
def test_video_frames_round_trip_and_show_the_plant(world_c, tmp_path, use_egl):
    client = p.connect(p.DIRECT)
    try:
        _scene(world_c, client)  # built before the recorder, like the simulator's walls
        out = tmp_path / "c.mp4"
        with VideoRecorder(client, world_c, out, fps=10, width=320, height=240,
                           use_egl=use_egl, hud=False) as rec:
            assert rec.renderer in (Renderer.EGL, Renderer.TINY)
            if not use_egl:
                assert rec.renderer == "tiny"
            rgb = rec.render()
            for k in range(10):
                p.stepSimulation(physicsClientId=client)
                frame = rec.capture(caption=f"frame {k}")
            assert frame.shape == (240, 320, 3) and frame.dtype == np.uint8
        if rec.renderer == Renderer.TINY:  # the plane it hid while recording shows again
            assert p.getVisualShapeData(0, physicsClientId=client)[0][7][3] == 1.0
        meta = json.loads(rec.metadata_path.read_text())
        assert meta["renderer"] == str(rec.renderer) and meta["frames"] == 10
        cap = cv2.VideoCapture(str(out))
        sizes = []
        ok, img = cap.read()
        while ok:
            sizes.append(img.shape)
            ok, img = cap.read()
        cap.release()
        assert sizes == [(240, 320, 3)] * 10
        assert "Video: h264" in _video_stream(out)

        # The walls show: the tops of the long walls are darker than any open floor.
        lum = rgb.astype(float).mean(axis=2)

        def lum_at(x: float, y: float, z: float) -> float:
            u, v = rec.project(x, y, z)
            return float(lum[int(v), int(u)])

        floor = min(lum_at(x, y, 0.0) for x in (3.0, 17.0) for y in (2.0, 6.0, 9.0))
        long_walls = [b for b in world_c.wall_boxes() if b.length_m > 5]
        assert len(long_walls) == 6
        for b in long_walls:
            assert lum_at(b.cx, b.cy, world_c.wall_height_m) < floor - 40, b
        u, v = rec.project(*world_c.patrol_points["p1"].at, 0.0)  # the red floor diamond
        r, g, bl = rgb[int(v), int(u)].astype(int)
        assert r > 120 and g < 80 and bl < 80
    finally:
        p.disconnect(client)


def test_recorder_reports_its_renderer(world_c, tmp_path):
    client = p.connect(p.DIRECT)
    try:
        rec = VideoRecorder(client, world_c, tmp_path / "r.mp4", width=64, height=48)
        # EGL exactly when the plugin loaded; the sidecar says the same.
        assert (rec.renderer == Renderer.EGL) == (rec._plugin >= 0)
        rec.close()
        rec.close()  # idempotent
        assert json.loads(rec.metadata_path.read_text())["renderer"] in ("egl", "tiny")
        assert p.getNumBodies(physicsClientId=client) == 0  # markers removed
    finally:
        p.disconnect(client)


def test_the_egl_shadow_map_is_off_unless_asked_and_the_sidecar_says_which(world_c, tmp_path):
    from amarl_sim.render.egl_shadows import shadow_switch

    images, states = {}, {}
    for shadows in (False, True):
        client = p.connect(p.DIRECT)
        try:
            _scene(world_c, client)
            rec = VideoRecorder(client, world_c, tmp_path / f"s{shadows}.mp4", width=160,
                                height=120, shadows=shadows)
            if rec.renderer != Renderer.EGL:  # no EGL here: TinyRenderer, never with shadows
                rec.capture(None)
                rec.close()
                assert json.loads(rec.metadata_path.read_text())["shadow_map"] is False
                continue
            # The pinned pybullet's plugin has the flag where this package looks for it.
            assert rec._shadow_switch is not None
            images[shadows] = rec.render().astype(int)
            states[shadows] = rec._shadow_switch.on
            rec.capture(None)
            rec.close()
            assert json.loads(rec.metadata_path.read_text())["shadow_map"] is shadows
        finally:
            p.disconnect(client)
    if images:  # EGL loaded
        assert states == {False: False, True: True}  # set before each image, per recorder
        assert np.abs(images[True] - images[False]).mean() > 0.5  # the shadow pass shows
    junk = tmp_path / "junk.so"
    junk.write_bytes(b"not an ELF file")
    assert shadow_switch(str(junk)) is None  # anything unexpected: the renderer as it is


def test_the_pinned_plugin_file_holds_the_shadow_flag_where_it_is_looked_for():
    # The plugin ships in pybullet's wheel, whether or not EGL loads on this machine.
    import importlib.util
    import mmap

    from amarl_sim.render import egl_shadows

    path = importlib.util.find_spec("eglRenderer").origin
    with open(path, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
        found = egl_shadows._symbols(m, (egl_shadows.SHADOW_FLAG, egl_shadows.EXPORTED))
    value, size, kind, flags = found[egl_shadows.SHADOW_FLAG]
    assert size == 1 and kind == egl_shadows._STT_OBJECT and flags & egl_shadows._SHF_WRITE
    assert found[egl_shadows.EXPORTED][2] == egl_shadows._STT_FUNC


def test_a_client_whose_plugin_was_unloaded_is_refused_not_crashed(world_c, tmp_path):
    client = p.connect(p.DIRECT)
    try:
        _scene(world_c, client)
        first = VideoRecorder(client, world_c, tmp_path / "1.mp4", width=64, height=48)
        first.close()
        if first.renderer == Renderer.EGL:
            # Loading eglRenderer again in this client would crash the interpreter.
            with pytest.raises(RuntimeError, match="cannot render any more"):
                VideoRecorder(client, world_c, tmp_path / "2.mp4", width=64, height=48)
        else:
            with VideoRecorder(client, world_c, tmp_path / "2.mp4", width=64, height=48) as rec:
                assert rec.capture().shape == (48, 64, 3)
    finally:
        p.disconnect(client)


def _final_pose(world, with_recorder: bool, use_egl: bool, tmp_path) -> tuple:
    client = p.connect(p.DIRECT)
    try:
        _scene(world, client)
        rec = None
        if with_recorder:
            rec = VideoRecorder(client, world, tmp_path / f"d{use_egl}.mp4", width=96,
                                height=72, use_egl=use_egl)
        box = _drop_box(client)
        for step in range(480):
            p.stepSimulation(physicsClientId=client)
            if rec is not None and step % 60 == 0:
                rec.capture()
        if rec is not None:
            rec.close()
        pos, orn = p.getBasePositionAndOrientation(box, physicsClientId=client)
        return pos + orn
    finally:
        p.disconnect(client)


@pytest.mark.parametrize("use_egl", [True, False], ids=["default", "tiny"])
def test_markers_do_not_change_the_physics(world_c, tmp_path, use_egl):
    without = _final_pose(world_c, False, use_egl, tmp_path)
    with_rec = _final_pose(world_c, True, use_egl, tmp_path)
    assert without[2] < 0.2  # it landed
    assert with_rec == without  # bit for bit


def test_recorder_rejects_bad_arguments(world_c, tmp_path):
    with pytest.raises(ValueError, match="fps"):
        VideoRecorder(0, world_c, tmp_path / "x.mp4", fps=0)
    with pytest.raises(ValueError, match="not a connected"):
        VideoRecorder(987, world_c, tmp_path / "x.mp4")


# -- H.264, HUD, top-down view ---------------------------------------------------------------


def _video_stream(path) -> str:
    """The video stream's line of ``ffmpeg -i`` (codec, pixel format, size), read from the file."""
    r = subprocess.run([imageio_ffmpeg.get_ffmpeg_exe(), "-hide_banner", "-i", str(path)],
                       capture_output=True, text=True, check=False)
    return next(line for line in r.stderr.splitlines() if "Video:" in line)


def _state(world, risks, battery=(90.0, 80.0), xy=((4.0, 6.0), (12.0, 6.0)), t=12.5) -> HudState:
    robots = tuple(
        RobotState(f"robot_{k}", "runner", battery[k], risks[k], "travel", "p1", "depot", xy[k])
        for k in range(len(risks))
    )
    return HudState(t, robots, world.mission.max_risk, world.mission.min_battery_pct, world.name)


def _red(img: np.ndarray) -> np.ndarray:
    b, g, r = (img[..., k].astype(int) for k in range(3))
    return (r > 170) & (g < 110) & (b < 110)


def _green(img: np.ndarray) -> np.ndarray:
    b, g, r = (img[..., k].astype(int) for k in range(3))
    return (g > 150) & (r < 130) & (b < 130)


def _bar(world, risks, battery=(90.0, 80.0)) -> tuple[np.ndarray, dict]:
    strip = np.zeros((hud_height(len(risks)), 640, 3), np.uint8)
    rects = draw_hud(strip, _state(world, risks, battery))
    return strip, rects


def _crop(img: np.ndarray, rect) -> np.ndarray:
    x0, y0, x1, y1 = rect
    return img[y0:y1, x0:x1]


def test_the_team_risk_bar_turns_red_over_the_bound_and_fills_in_proportion(world_c):
    assert world_c.mission.max_risk == 0.1  # the bar spans 1.5 x the bound: 0.15
    strip, rects = _bar(world_c, (0.03, 0.04))  # team risk 0.07: under the bound
    under = _crop(strip, rects["team_risk_bar"])
    assert not _red(under).any()
    assert _green(under).any(axis=0).mean() == pytest.approx(0.07 / 0.15, abs=0.02)
    strip, rects = _bar(world_c, (0.06, 0.07))  # 0.13: over it
    over = _crop(strip, rects["team_risk_bar"])
    assert not _green(over).any()
    assert _red(over).any(axis=0).mean() == pytest.approx(0.13 / 0.15, abs=0.02)


def test_each_robot_has_a_battery_bar_that_turns_red_below_the_minimum(world_c):
    assert world_c.mission.min_battery_pct == 30
    strip, rects = _bar(world_c, (0.01, 0.01), battery=(64.0, 21.0))
    ok = _crop(strip, rects["battery_bar:robot_0"])
    low = _crop(strip, rects["battery_bar:robot_1"])
    assert not _red(ok).any() and _green(ok).any(axis=0).mean() == pytest.approx(0.64, abs=0.02)
    assert not _green(low).any() and _red(low).any(axis=0).mean() == pytest.approx(0.21, abs=0.03)
    assert rects["battery_bar:robot_1"][1] > rects["battery_bar:robot_0"][1]  # one row each


def test_the_video_is_h264_with_the_hud_in_it_and_says_so(world_c, tmp_path):
    client = p.connect(p.DIRECT)
    try:
        _scene(world_c, client)
        out = tmp_path / "hud.mp4"
        states = [_state(world_c, risks, t=t) for t, risks in ((0.0, (0.0, 0.0)),
                  (0.5, (0.03, 0.04)), (1.0, (0.06, 0.07)))]
        with VideoRecorder(client, world_c, out, fps=4, width=320, height=240) as rec:
            for s in states:
                frame = rec.capture(s)
        h = 240 + hud_height(2)
        assert frame.shape == (h, 640, 3)  # padded to the HUD's width
        stream = _video_stream(out)
        assert "Video: h264" in stream and "yuv420p" in stream and f"640x{h}" in stream
        meta = json.loads(rec.metadata_path.read_text())
        assert meta["codec"] == "h264" and meta["pix_fmt"] == "yuv420p"
        assert (meta["width"], meta["height"], meta["frames"]) == (640, h, 3)
        assert meta["renderer"] == str(rec.renderer) and meta["view"] == "overview"
        assert meta["sim_time_s"] == [0.0, 1.0] and meta["hud"] is True
        assert meta["camera"]["overview"]["eye_m"] == list(rec.eye)
        cap = cv2.VideoCapture(str(out))
        decoded = []
        ok, img = cap.read()
        while ok:
            decoded.append(img)
            ok, img = cap.read()
        cap.release()
        assert len(decoded) == 3
        bar = rec.hud_rects["team_risk_bar"]
        # Through the encoder: the bar of the frame over the bound is red, the one under it not.
        assert _red(_crop(decoded[2], bar)).any(axis=0).mean() > 0.8
        assert not _red(_crop(decoded[1], bar)).any(axis=0).mean() > 0.05
    finally:
        p.disconnect(client)


@pytest.mark.parametrize("use_egl", [True, False], ids=["default", "tiny"])
def test_topdown_shows_the_dose_map_under_the_plant_and_each_robots_trail(world_c, tmp_path,
                                                                          use_egl):
    client = p.connect(p.DIRECT)
    try:
        _scene(world_c, client)
        rec = VideoRecorder(client, world_c, tmp_path / "td.mp4", width=320, height=240,
                            view="topdown", use_egl=use_egl)
        rgb = rec.render_topdown()
        bgr = rgb[..., ::-1].astype(int)

        def at(x: float, y: float, z: float = 0.0) -> np.ndarray:
            u, v = rec.project(x, y, z, "topdown")
            return bgr[int(v), int(u)]

        src = world_c.sources[0]
        hot = at(src.at[0] + src.radius_m + 0.6, src.at[1])
        cool = at(3.0, 10.0)  # a room corner far from both sources
        b, g, r = hot
        assert r - b > 100 and g < cool[1] - 60  # YlOrRd: hot is red, cool is pale yellow
        wall = next(w for w in world_c.wall_boxes() if w.length_m > 5)
        b, g, r = at(wall.cx, wall.cy, world_c.wall_height_m)
        assert max(b, g, r) - min(b, g, r) < 25  # the walls stand grey on the map
        # The robot drives east along the corridor: its trail is drawn in its colour.
        for x in (4.0, 6.0, 8.0):
            frame = rec.capture(_state(world_c, (0.0, 0.0), xy=((x, 6.0), (12.0, 6.0))))
        pad = (frame.shape[1] - 320) // 2
        u, v = rec.project(5.0, 6.0, 0.0, "topdown")
        near = frame[int(v) - 2 : int(v) + 3, pad + int(u) - 2 : pad + int(u) + 3].astype(int)
        assert np.abs(near - np.array(ROBOT_BGR[0])).sum(axis=-1).min() < 60
        assert rec.hud_rects["legend"][1] > 240  # the dose-rate scale is in the HUD
        rec.close()
        assert json.loads(rec.metadata_path.read_text())["camera"]["topdown"]["fov_deg"] > 0
    finally:
        p.disconnect(client)


def test_run_routes_hands_the_running_mission_to_the_recorder(plant_c):
    from amarl_sim.sim.mission import run_routes

    class Probe:
        renderer = "probe"

        def __init__(self) -> None:
            self.states: list[HudState] = []

        def capture(self, mission) -> None:
            self.states.append(mission_state(mission))

        def close(self) -> None:
            pass

    probe = Probe()
    report = run_routes(plant_c.world, plant_c.fleet, plant_c.option_paths,
                        {"robot_0": ["p1", "depot"]}, recorder_factory=lambda c: probe)
    s = probe.states
    assert report["video_renderer"] == "probe"
    assert s[0].time_s == 0.0 and [r.battery_pct for r in s[0].robots] == [100.0, 100.0]
    assert s[0].robots[0].doing == "-> p1" and s[0].robots[1].doing == "at depot"
    assert all(b.time_s > a.time_s for a, b in zip(s, s[1:], strict=False))
    assert any(st.robots[0].doing == "inspecting p1" for st in s)
    last = s[-1].robots[0]
    assert last.battery_pct == pytest.approx(report["robots"]["robot_0"]["battery_left_pct"])
    assert s[-1].team_risk == pytest.approx(report["team_risk"])
    assert s[-1].max_risk == plant_c.world.mission.max_risk
