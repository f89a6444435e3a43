"""Off-screen video of a PyBullet plant: an overview camera, a top-down camera over the dose
map with the robots' trails, and a heads-up display of the mission, in H.264.

The recorder renders with pybullet's eglRenderer plugin where it loads (Mesa's software EGL on
a CPU machine, the GPU's EGL where there is one) and with TinyRenderer otherwise; ``renderer``
says which, and the sidecar ``<video>.json`` records it. It adds visual-only marker bodies
(mass 0, no collision shape) for the patrol points, the depot and the sources, so the physics is
the same with and without a recorder. Frames go to the ffmpeg that ``imageio-ffmpeg`` bundles,
which encodes H.264 (yuv420p, ``+faststart``): the codec and layout that browsers play.

The eglRenderer plugin draws only the bodies created after it loads. Bodies that already exist
when the recorder starts (a simulator's walls and robots) are therefore mirrored by visual-only
copies, which ``capture`` moves to their originals' poses before each frame. Use one recorder
per client at a time.

The recorder renders and records; what is drawn over the camera images and how a frame is laid
out (panels above the HUD strip) is :mod:`amarl_sim.render.panels`.
"""

from __future__ import annotations

import importlib.util
import json
import math
import queue
import threading
from collections.abc import Sequence
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import cv2
import imageio_ffmpeg
import numpy as np

from amarl_sim.geometry import Point, point_in_polygon
from amarl_sim.render.egl_shadows import ShadowSwitch, shadow_switch
from amarl_sim.render.hud import HudState, mission_state
from amarl_sim.render.panels import FrameLayout, PanelCamera, PanelPainter, dose_map
from amarl_sim.util.quiet import quiet_c_output
from amarl_sim.world import World

with quiet_c_output(1, 2):  # pybullet's import prints a build-time banner to the C-level output
    import pybullet as p

PATROL_RGBA = (0.9, 0.05, 0.05, 1.0)
DEPOT_RGBA = (0.1, 0.25, 0.65, 1.0)
SOURCE_RGBA = (0.45, 0.0, 0.6, 0.55)
SOURCE_CORE_RGBA = (0.05, 0.0, 0.08, 1.0)
FLOOR_RGBA = (0.93, 0.92, 0.88, 1.0)
#: Height (m) of the patrol-point diamonds above the walls, so that no wall hides them.
MARKER_ABOVE_WALLS_M = 0.35
#: Half thickness (m) of the floor discs and pads: enough to stay clear of the floor slab in
#: a 16-bit depth buffer, where thinner ones flicker through it.
FLAT_HALF_M = 0.015
#: Overview camera: vertical field of view, and elevation of the view direction (90 = down).
CAMERA_FOV_DEG = 45.0
CAMERA_ELEVATION_DEG = 62.0
LIGHT_DIRECTION = (0.1, -0.6, 1.0)
#: eglRenderer puts its light at ``lightDirection`` itself and shadow-maps a fixed box around
#: the origin, which cuts bright and dark bands (and stripes) across a plant larger than about
#: 10 m. With the light 1 km away the bands fade to a soft gradient and the stripes go.
EGL_LIGHT_DISTANCE_M = 1000.0
#: Top-down camera: so high above the plant that its view is nearly orthographic (a 1 m wall's
#: top and foot differ by 0.5 % in scale); pybullet's TinyRenderer draws nothing through a
#: true orthographic projection matrix.
TOPDOWN_HEIGHT_M = 200.0
#: Margin around the plant in the top-down panel, as a fraction of its size.
TOPDOWN_MARGIN = 0.04
TOPDOWN_BG_BGR = (238, 238, 238)
#: The video's codec and encoder settings: H.264 in yuv420p (what browsers decode) with the
#: index at the front of the file (``+faststart``), so that a browser starts playing at once;
#: CRF 20 keeps the HUD's small text sharp.
CODEC = "h264"
PIX_FMT = "yuv420p"
FFMPEG_OUTPUT = ["-preset", "veryfast", "-crf", "20", "-movflags", "+faststart"]
#: Frames rendered ahead of the encoder at most (each a few MB at most).
ENCODER_QUEUE = 4


class View(StrEnum):
    """Which camera panels a video shows, side by side."""

    OVERVIEW = "overview"  # looking north and down at 62 degrees
    TOPDOWN = "topdown"  # straight down, over the dose map, with the robots' trails
    BOTH = "both"  # overview left, top-down right

    @property
    def panels(self) -> tuple[str, ...]:
        return ("overview", "topdown") if self is View.BOTH else (self.value,)


class Renderer(StrEnum):
    """Which pybullet renderer draws the frames."""

    EGL = "egl"
    TINY = "tiny"


@dataclass
class _Mirror:
    """A visual-only copy of one visual shape of a body that existed before the plugin."""

    ghost: int
    body: int
    link: int
    static: bool


class VideoRecorder:
    """Records a video of the plant in ``client_id``, with a heads-up display of the mission.

    Call :meth:`capture` once per frame, with the running mission (a ``MissionSim``) or a
    :class:`~amarl_sim.render.hud.HudState`, and :meth:`close` at the end (or use the recorder
    as a context manager). The frame is the camera panels of ``view`` side by side, each
    ``width`` x ``height``, above the HUD strip; a video narrower than the HUD is padded to
    :data:`~amarl_sim.render.hud.HUD_MIN_WIDTH`. The video file starts with the first frame.

    Args:
        client_id: the PyBullet client (DIRECT mode) that holds the plant.
        world: the plant, for the markers, the cameras and the dose map.
        out_path: the video file (H.264; ``.mp4``); ``<out_path>.json`` gets the metadata.
            ``None``: no file; :meth:`frame` renders frames for the caller (an env's
            ``render()``).
        fps: frames per second of the video file.
        width: width of each camera panel in pixels.
        height: height of each camera panel in pixels.
        use_egl: try the eglRenderer plugin first; ``False`` forces TinyRenderer.
        labels: write the patrol-point, depot and robot names on the panels.
        view: ``overview``, ``topdown`` or ``both`` (see :class:`View`).
        hud: draw the HUD strip under the panels.
        shadows: let eglRenderer draw its shadow map (a 4096 x 4096 pass before every image:
            little on a GPU, most of a frame on a CPU's software rasteriser, see
            :mod:`amarl_sim.render.egl_shadows`). Off by default, as TinyRenderer draws here.
    """

    def __init__(
        self,
        client_id: int,
        world: World,
        out_path: str | Path | None,
        fps: int = 20,
        width: int = 640,
        height: int = 480,
        *,
        use_egl: bool = True,
        labels: bool = True,
        view: str = View.OVERVIEW,
        hud: bool = True,
        shadows: bool = False,
    ) -> None:
        if fps <= 0:
            raise ValueError(f"fps must be > 0, got {fps}")
        if width < 16 or height < 16:
            raise ValueError(f"width and height must be >= 16 pixels, got {width}x{height}")
        if view not in tuple(View):
            raise ValueError(f"view must be one of {', '.join(View)}, got {view!r}")
        if not p.isConnected(client_id):
            raise ValueError(f"client_id {client_id} is not a connected pybullet client")
        self.client = client_id
        self.world = world
        self.out_path = Path(out_path) if out_path is not None else None
        self.metadata_path = (
            self.out_path.with_name(self.out_path.name + ".json") if self.out_path else None
        )
        self.use_egl = use_egl
        self.fps = fps
        self.width = width
        self.height = height
        self.labels = labels
        self.view = View(view)
        self.hud = hud
        self.shadows = shadows
        self._shadow_switch: ShadowSwitch | None = None
        self.frames = 0
        self.frame_size: tuple[int, int] | None = None  # (width, height) once the file starts
        self._times: list[float] = []
        self._plugin = -1
        self._mirrors: list[_Mirror] = []
        self.markers: list[int] = []
        self._floor_bodies: list[int] = []
        self._seg_kinds: np.ndarray | None = None  # by segmentation id + 1, see _topdown
        self._writer: Any = None
        self._open = True

        self._check_client_can_render()
        # Read the existing bodies' visuals first: once the plugin is loaded, getVisualShapeData
        # asks the plugin, which knows only the bodies created after it.
        existing = [self._visual_data(p.getBodyUniqueId(i, physicsClientId=self.client))
                    for i in range(p.getNumBodies(physicsClientId=self.client))]
        self.renderer = self._load_egl() if use_egl else Renderer.TINY
        self._hidden_planes: list[tuple[int, int, int, tuple]] = []
        for body, static, shapes in existing:
            if self.renderer == Renderer.EGL:
                self._mirror_body(body, static, shapes)
            else:
                self._hide_planes(body, shapes)
        self._add_markers()
        self.view_matrix, self.projection_matrix = self._overview_camera()
        cameras = {"overview": PanelCamera(self.view_matrix, self.projection_matrix, width, height)}
        legend = None
        if "topdown" in self.view.panels:
            self.topdown_view_matrix, self.topdown_projection_matrix = self._topdown_camera()
            cameras["topdown"] = PanelCamera(
                self.topdown_view_matrix, self.topdown_projection_matrix, width, height
            )
            heat_bgr, self.legend = dose_map(world, cameras["topdown"], FLOOR_RGBA)
            legend = self.legend
            self._heat_floor = np.ascontiguousarray(heat_bgr[..., ::-1])  # RGB, as rendered
            self._heat_floor_bgr = np.ascontiguousarray(heat_bgr)
            self._topdown_bg_bgr = np.empty_like(heat_bgr)
            self._topdown_bg_bgr[:] = TOPDOWN_BG_BGR
        self.painter = PanelPainter(world, cameras, world.wall_height_m + MARKER_ABOVE_WALLS_M)
        self.layout = FrameLayout(hud, legend, self.out_path)
        if self.out_path is not None:
            self.out_path.parent.mkdir(parents=True, exist_ok=True)

    # -- setup --------------------------------------------------------------------------------

    def _check_client_can_render(self) -> None:
        """Refuse a client whose eglRenderer plugin was unloaded (by an earlier recorder).

        pybullet 3.2.7 then has no renderer left for the client: images come back blank,
        getVisualShapeData fails, and loading the plugin again crashes the process.
        """
        c = self.client
        probe = self._visual_body(
            p.createVisualShape(p.GEOM_SPHERE, radius=0.01, physicsClientId=c), [0, 0, -50]
        )
        try:
            p.getVisualShapeData(probe, physicsClientId=c)
        except p.error:
            raise RuntimeError(
                f"pybullet client {c} cannot render any more: an earlier VideoRecorder closed and "
                "unloaded eglRenderer in it (pybullet cannot load it twice in one client); keep "
                "one recorder open for the client's whole life, or record in a new client"
            ) from None
        finally:
            p.removeBody(probe, physicsClientId=c)

    def _load_egl(self) -> Renderer:
        with quiet_c_output(1, 2):  # the plugin prints its EGL set-up to the C-level output
            return self._load_egl_plugin()

    def _load_egl_plugin(self) -> Renderer:
        spec = importlib.util.find_spec("eglRenderer")
        if spec is None or spec.origin is None:
            return Renderer.TINY
        try:
            plugin = p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=self.client)
        except p.error:
            return Renderer.TINY
        if plugin < 0:
            return Renderer.TINY
        self._plugin = plugin
        self._shadow_switch = shadow_switch(spec.origin)
        return Renderer.EGL

    def _visual_body(self, shape: int, pos, orn=(0.0, 0.0, 0.0, 1.0)) -> int:
        # Mass 0 and no collision shape: seen by the renderers, never by the physics.
        return p.createMultiBody(
            baseMass=0, baseCollisionShapeIndex=-1, baseVisualShapeIndex=shape,
            basePosition=pos, baseOrientation=orn, physicsClientId=self.client,
        )

    def _visual_data(self, body: int) -> tuple[int, bool, list[tuple]]:
        """(body, whether it never moves, its visual shapes) of an existing body."""
        c = self.client
        static = (
            p.getNumJoints(body, physicsClientId=c) == 0
            and p.getDynamicsInfo(body, -1, physicsClientId=c)[0] == 0
        )
        return body, static, list(p.getVisualShapeData(body, physicsClientId=c))

    def _mirror_body(self, body: int, static: bool, shapes: list[tuple]) -> None:
        c = self.client
        for shape in shapes:
            # Textures are not copied: their ids belong to the renderer that loaded them.
            _, link, geom, dims, mesh_file, local_pos, local_orn, rgba = shape[:8]
            kwargs: dict = {}
            if geom == p.GEOM_BOX:
                kwargs = {"halfExtents": [d / 2 for d in dims]}
            elif geom == p.GEOM_SPHERE:
                kwargs = {"radius": dims[0]}
            elif geom in (p.GEOM_CYLINDER, p.GEOM_CAPSULE):
                kwargs = {"length": dims[0], "radius": dims[1]}
            elif geom == p.GEOM_MESH and mesh_file and Path(mesh_file.decode()).exists():
                kwargs = {"fileName": mesh_file.decode(), "meshScale": list(dims)}
            else:
                continue  # planes have no visual; meshes made from vertex lists cannot be read back
            vs = p.createVisualShape(
                geom, rgbaColor=rgba, visualFramePosition=local_pos,
                visualFrameOrientation=local_orn, physicsClientId=c, **kwargs,
            )
            pos, orn = self._link_frame(body, link)
            self._mirrors.append(_Mirror(self._visual_body(vs, pos, orn), body, link, static))

    def _hide_planes(self, body: int, shapes: list[tuple]) -> None:
        """Make TinyRenderer skip a plane's checkerboard: it draws it at a third of the speed.

        A visual-only change, undone on close; the recorder's floor slabs show the floor.
        """
        for k, shape in enumerate(shapes):
            link, geom, rgba = shape[1], shape[2], shape[7]
            if geom == p.GEOM_PLANE:
                p.changeVisualShape(body, link, shapeIndex=k, rgbaColor=(*rgba[:3], 0.0),
                                    physicsClientId=self.client)
                self._hidden_planes.append((body, link, k, rgba))

    def _link_frame(self, body: int, link: int) -> tuple[tuple, tuple]:
        """World pose of a link's URDF frame, the frame its visual shapes are given in."""
        c = self.client
        if link >= 0:
            state = p.getLinkState(body, link, physicsClientId=c)
            return state[4], state[5]
        # The base pose pybullet reports is its inertial frame: undo the inertial offset.
        pos, orn = p.getBasePositionAndOrientation(body, physicsClientId=c)
        info = p.getDynamicsInfo(body, -1, physicsClientId=c)
        inv_pos, inv_orn = p.invertTransform(info[3], info[4])
        return p.multiplyTransforms(pos, orn, inv_pos, inv_orn)

    def _add_markers(self) -> None:
        c, w = self.client, self.world
        for rx0, ry0, rx1, ry1 in _floor_rects(w.outline):
            slab = p.createVisualShape(
                p.GEOM_BOX, halfExtents=[(rx1 - rx0) / 2, (ry1 - ry0) / 2, 0.01],
                rgbaColor=FLOOR_RGBA, physicsClientId=c,
            )
            # Top 2 mm above z = 0: over a simulator's floor, under everything else.
            self.markers.append(self._visual_body(slab, [(rx0 + rx1) / 2, (ry0 + ry1) / 2, -0.008]))
            self._floor_bodies.append(self.markers[-1])

        flat_z = 0.002 + FLAT_HALF_M
        top = w.wall_height_m + MARKER_ABOVE_WALLS_M
        pole = p.createVisualShape(
            p.GEOM_CYLINDER, radius=0.045, length=top, rgbaColor=PATROL_RGBA, physicsClientId=c
        )
        # A cube turned 45 degrees about x and z: a diamond from the side and from above.
        # (eglRenderer cannot draw meshes given as vertex lists, so no true octahedron.)
        diamond = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[0.2, 0.2, 0.2], rgbaColor=PATROL_RGBA, physicsClientId=c
        )
        diamond_orn = p.getQuaternionFromEuler([math.pi / 4, 0.0, math.pi / 4])
        pad_shape = p.createVisualShape(
            p.GEOM_BOX, halfExtents=[0.3, 0.3, FLAT_HALF_M], rgbaColor=PATROL_RGBA,
            physicsClientId=c,
        )
        flat_45 = p.getQuaternionFromEuler([0.0, 0.0, math.pi / 4])
        for loc in w.patrol_points.values():
            x, y = loc.at
            self.markers.append(self._visual_body(pole, [x, y, top / 2]))
            self.markers.append(self._visual_body(diamond, [x, y, top], diamond_orn))
            self.markers.append(self._visual_body(pad_shape, [x, y, flat_z], flat_45))

        depot = p.createVisualShape(
            p.GEOM_CYLINDER, radius=0.6, length=2 * FLAT_HALF_M, rgbaColor=DEPOT_RGBA,
            physicsClientId=c,
        )
        self.markers.append(self._visual_body(depot, [*w.depot.at, flat_z]))

        for s in w.sources:
            halo = p.createVisualShape(
                p.GEOM_SPHERE, radius=s.radius_m, rgbaColor=SOURCE_RGBA, physicsClientId=c
            )
            core = p.createVisualShape(
                p.GEOM_CYLINDER, radius=s.radius_m, length=2 * FLAT_HALF_M,
                rgbaColor=SOURCE_CORE_RGBA, physicsClientId=c,
            )
            self.markers.append(self._visual_body(core, [*s.at, flat_z]))
            self.markers.append(self._visual_body(halo, [*s.at, 0.6 * s.radius_m]))

    def _overview_camera(self) -> tuple[list[float], list[float]]:
        """A camera looking down from the south that frames the whole plant, walls included."""
        w = self.world
        x0, y0, x1, y1 = w.bounds
        target = np.array([(x0 + x1) / 2, (y0 + y1) / 2, 0.0])
        elev = math.radians(CAMERA_ELEVATION_DEG)
        forward = np.array([0.0, math.cos(elev), -math.sin(elev)])
        right = np.array([1.0, 0.0, 0.0])
        up = np.cross(right, forward)
        tan_v = math.tan(math.radians(CAMERA_FOV_DEG) / 2) * 0.94  # 6 % margin
        tan_h = tan_v * self.width / self.height
        corners = np.array([
            [cx, cy, cz] for cx in (x0, x1) for cy in (y0, y1)
            for cz in (0.0, w.wall_height_m + MARKER_ABOVE_WALLS_M)
        ])
        # The far side looks smaller than the near side: slide the target along the camera's
        # up axis until the plant sits in the middle of the frame, then fit the distance.
        for _ in range(8):
            q = corners - target
            depth = q @ forward
            distance = float(np.max(np.maximum(
                np.abs(q @ right) / tan_h, np.abs(q @ up) / tan_v) - depth))
            v = (q @ up) / (depth + distance)
            target = target + up * (v.max() + v.min()) / 2 * distance
        eye = target - forward * distance
        self.eye = tuple(float(v) for v in eye)
        self.target = tuple(float(v) for v in target)
        view = p.computeViewMatrix(self.eye, self.target, up.tolist(), physicsClientId=self.client)
        # Near and far planes hug the plant: EGL's depth buffer may have only 16 bits, and a
        # loose near plane makes the floor markers flicker through the floor.
        depths = (corners - eye) @ forward
        near, far = max(0.1, 0.5 * float(depths.min())), 1.5 * float(depths.max())
        proj = p.computeProjectionMatrixFOV(
            CAMERA_FOV_DEG, self.width / self.height, near, far, physicsClientId=self.client
        )
        return list(view), list(proj)

    def _topdown_camera(self) -> tuple[list[float], list[float]]:
        """A camera straight down from high above, framing the plant with a small margin."""
        x0, y0, x1, y1 = self.world.bounds
        cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
        half_w = (x1 - x0) / 2 * (1 + 2 * TOPDOWN_MARGIN)
        half_h = (y1 - y0) / 2 * (1 + 2 * TOPDOWN_MARGIN)
        half_h = max(half_h, half_w * self.height / self.width)  # fit the wider of the two
        top = self.world.wall_height_m + MARKER_ABOVE_WALLS_M
        eye_z = TOPDOWN_HEIGHT_M + top
        self.topdown_eye = (cx, cy, eye_z)
        self.topdown_fov_deg = math.degrees(2 * math.atan(half_h / (eye_z - top)))
        view = p.computeViewMatrix(self.topdown_eye, (cx, cy, 0.0), (0.0, 1.0, 0.0),
                                   physicsClientId=self.client)
        proj = p.computeProjectionMatrixFOV(
            self.topdown_fov_deg, self.width / self.height, eye_z - top - 1.0, eye_z + 1.0,
            physicsClientId=self.client,
        )
        return list(view), list(proj)

    # -- use ----------------------------------------------------------------------------------

    def project(
        self, x: float, y: float, z: float = 0.0, panel: str = "overview"
    ) -> tuple[float, float]:
        """Pixel (column, row) of ``panel`` (``overview`` or ``topdown``) where its camera sees
        the world point (x, y, z) in m, in that panel's own pixels."""
        return self.painter.project(x, y, z, panel)

    @property
    def hud_rects(self) -> dict[str, tuple[int, int, int, int]]:
        """The HUD's areas in the last frame (name -> x0, y0, x1, y1 in the frame's pixels)."""
        return self.layout.rects

    def _camera_image(self, view: list[float], proj: list[float], segmentation: bool) -> tuple:
        c = self.client
        for m in self._mirrors:
            if not m.static:
                pos, orn = self._link_frame(m.body, m.link)
                p.resetBasePositionAndOrientation(m.ghost, pos, orn, physicsClientId=c)
        if self.renderer == Renderer.EGL:
            # Once loaded, the plugin draws every image whatever the renderer flag; no shadow=.
            scale = EGL_LIGHT_DISTANCE_M / math.hypot(*LIGHT_DIRECTION)
            kwargs = {"lightDirection": [scale * v for v in LIGHT_DIRECTION]}
            if self._shadow_switch is not None:  # one flag for the process: set it every time
                self._shadow_switch.set(self.shadows)
        else:
            # TinyRenderer's shadows halve its frame rate and add little from above.
            kwargs = {"renderer": p.ER_TINY_RENDERER, "shadow": 0,
                      "lightDirection": list(LIGHT_DIRECTION)}
        flags = 0 if segmentation else p.ER_NO_SEGMENTATION_MASK
        with quiet_c_output(1):  # eglRenderer reports its GL vendor on stdout
            img = p.getCameraImage(self.width, self.height, view, proj, flags=flags,
                                   physicsClientId=c, **kwargs)
        rgba = np.asarray(img[2], dtype=np.uint8).reshape(self.height, self.width, 4)
        seg = np.asarray(img[4]).reshape(self.height, self.width) if segmentation else None
        return rgba, seg

    def render(self) -> np.ndarray:
        """The overview camera's view, as an RGB uint8 array of shape (height, width, 3)."""
        rgba = self._camera_image(self.view_matrix, self.projection_matrix, False)[0]
        return np.ascontiguousarray(rgba[:, :, :3])

    def render_topdown(self) -> np.ndarray:
        """The top-down camera's view with the dose map on the floor, as RGB uint8 (height,
        width, 3): the floor's pixels (by the segmentation mask) take the dose-rate colours,
        so walls, markers and robots stand on the map."""
        if "topdown" not in self.view.panels:
            raise RuntimeError(f"{self.out_path}: this recorder's view is {self.view.value}")
        return self._topdown(bgr=False)

    def _topdown(self, bgr: bool) -> np.ndarray:
        rgba, seg = self._camera_image(self.topdown_view_matrix, self.topdown_projection_matrix,
                                       True)
        img = cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGR if bgr else cv2.COLOR_RGBA2RGB)
        if self._seg_kinds is None:
            # What each body's pixels take: 0 their own, 1 the dose map (the floor), 2 the
            # background (nothing drawn, -1: index 0; TinyRenderer: or a plane it hides).
            # Ids above the table (later bodies) clip to its last entry, 0.
            ids = self._floor_bodies + [b for b, *_ in self._hidden_planes]
            kinds = np.zeros(max(ids, default=0) + 3, np.uint8)
            kinds[0] = 2
            kinds[np.asarray(self._floor_bodies, int) + 1] = 1
            kinds[np.asarray([b for b, *_ in self._hidden_planes], int) + 1] = 2
            self._seg_kinds = kinds
        kind = np.take(self._seg_kinds, seg + 1, mode="clip")
        heat = self._heat_floor_bgr if bgr else self._heat_floor
        bg = self._topdown_bg_bgr if bgr else self._topdown_bg_bgr[..., ::-1]
        img = cv2.copyTo(heat, (kind == 1).view(np.uint8), img)  # masked copies, in place
        return cv2.copyTo(np.ascontiguousarray(bg), (kind == 2).view(np.uint8), img)

    def capture(self, mission: Any = None, caption: str | None = None) -> np.ndarray:
        """Render one frame, write it to the video and return it (BGR, as written; read-only:
        the encoder's feed may still hold it).

        Args:
            mission: the running mission (a ``MissionSim``) or a :class:`HudState`: the HUD's
                figures, the robot labels and the trails come from it. ``None``: the HUD shows
                the caption alone, and no robot is labelled.
            caption: text for the HUD's header (without a HUD: the top-left corner).
        """
        if self.out_path is None:
            raise RuntimeError("this recorder has no video file (out_path=None): use frame()")
        frame = self.frame(mission, caption)
        self._write(frame)
        return frame  # read-only: the encoder may not have taken it yet

    def frame(self, mission: Any = None, caption: str | None = None) -> np.ndarray:
        """Render one frame as :meth:`capture` does (BGR, HUD included) without writing it."""
        if not self._open:
            raise RuntimeError(f"{self.out_path}: the recorder is closed")
        state = mission if isinstance(mission, HudState) or mission is None else None
        if state is None and mission is not None:
            state = mission_state(mission)
        if state is not None:
            self._times.append(state.time_s)
        panels = []
        for name in self.view.panels:
            if name == "overview":  # RGBA straight to BGR: one copy of the image, not two
                rgba = self._camera_image(self.view_matrix, self.projection_matrix, False)[0]
                panel = cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGR)
                if self.labels:
                    self.painter.labels(panel)
            else:
                panel = self._topdown(bgr=True)
                if state is not None:
                    self.painter.trails(panel, state)
                if self.labels:
                    self.painter.labels(panel, "topdown")
            if state is not None and self.labels:
                self.painter.robot_labels(panel, state, name)
            panels.append(panel)
        return self.layout.compose(panels, state, caption)

    def _write(self, frame: np.ndarray) -> None:
        """Hand the frame to the encoder (its feed writes it into ffmpeg's pipe)."""
        h, w = frame.shape[:2]
        if self._writer is None:
            self.frame_size = (w, h)
            frames = imageio_ffmpeg.write_frames(
                str(self.out_path), (w, h), pix_fmt_in="bgr24", pix_fmt_out=PIX_FMT,
                fps=float(self.fps), codec="libx264", quality=None, macro_block_size=2,
                ffmpeg_log_level="error", output_params=FFMPEG_OUTPUT,
            )
            try:
                frames.send(None)  # starts ffmpeg
            except (OSError, RuntimeError) as exc:
                raise OSError(f"{self.out_path}: cannot start the H.264 encoder: {exc}") from exc
            self._writer = _EncoderFeed(frames, self.out_path)
        elif (w, h) != self.frame_size:
            raise ValueError(f"{self.out_path}: frame size {w}x{h} differs from the video's "
                             f"{self.frame_size[0]}x{self.frame_size[1]}")
        frame = np.ascontiguousarray(frame)
        frame.flags.writeable = False  # the encoder's thread reads it after capture returns
        self._writer.send(frame)
        self.frames += 1

    @property
    def shadow_map(self) -> bool:
        """Whether the images have shadows: eglRenderer's shadow map, on unless the switch was
        found and ``shadows`` is off; TinyRenderer draws here without."""
        if self.renderer != Renderer.EGL:
            return False
        return self.shadows or self._shadow_switch is None

    def metadata(self) -> dict:
        """What the sidecar JSON records about the video."""
        w, h = self.frame_size or (0, 0)
        cameras: dict[str, dict] = {
            "overview": {"eye_m": self.eye, "target_m": self.target, "fov_deg": CAMERA_FOV_DEG,
                         "elevation_deg": CAMERA_ELEVATION_DEG},
        }
        if "topdown" in self.view.panels:
            cameras["topdown"] = {"eye_m": self.topdown_eye, "fov_deg": self.topdown_fov_deg}
        return {
            "video": self.out_path.name, "world": self.world.name, "renderer": str(self.renderer),
            "codec": CODEC, "pix_fmt": PIX_FMT, "encoder": "libx264 (imageio-ffmpeg)",
            "fps": self.fps, "width": w, "height": h, "frames": self.frames,
            "duration_s": round(self.frames / self.fps, 3), "view": self.view.value,
            "panels": list(self.view.panels), "panel_width": self.width,
            "panel_height": self.height, "hud": self.hud, "shadow_map": self.shadow_map,
            "sim_time_s": [self._times[0], self._times[-1]] if self._times else None,
            "camera": cameras, "camera_eye_m": self.eye, "camera_target_m": self.target,
        }

    def close(self) -> None:
        """Finish the video, write the sidecar JSON, remove the markers and unload the plugin.

        Safe to call twice, and after the client has been disconnected. After an EGL recorder
        closes, its client cannot render again (see :meth:`_check_client_can_render`): keep one
        recorder open across the episodes of a client. With no frame captured, no video file
        is written (the sidecar says ``frames: 0``).
        """
        if self._open:
            self._open = False
            if self._writer is not None:
                self._writer.close()  # waits for ffmpeg to finish the file
                self._writer = None
            if self.metadata_path is not None:
                self.metadata_path.write_text(json.dumps(self.metadata(), indent=2) + "\n")
        if p.isConnected(self.client):
            for body in self.markers + [m.ghost for m in self._mirrors]:
                p.removeBody(body, physicsClientId=self.client)
            for body, link, k, rgba in self._hidden_planes:
                p.changeVisualShape(body, link, shapeIndex=k, rgbaColor=rgba,
                                    physicsClientId=self.client)
            if self._plugin >= 0:
                with quiet_c_output(1, 2):
                    p.unloadPlugin(self._plugin, physicsClientId=self.client)
        self.markers, self._mirrors, self._hidden_planes, self._plugin = [], [], [], -1
        self._floor_bodies = []

    def hand_over(self, client_id: int) -> VideoRecorder:
        """Close this recorder and return one on ``client_id`` that goes on writing the same
        video: one file and one sidecar for several episodes, each in its own client (the
        eglRenderer plugin loads once per client, see :meth:`_check_client_can_render`).

        The new recorder has this one's settings; the HUD keeps the first frame's layout.
        """
        carried = (self._writer, self.frame_size, self.frames, self._times, self.layout.rows)
        self._writer, self._open = None, False  # the file goes on: no finish, no sidecar here
        self.close()
        try:
            successor = VideoRecorder(
                client_id, self.world, self.out_path, self.fps, self.width, self.height,
                use_egl=self.use_egl, labels=self.labels, view=self.view, hud=self.hud,
                shadows=self.shadows,
            )
        except BaseException:
            if carried[0] is not None:
                carried[0].close()  # finish what was written; no successor to go on
            raise
        (successor._writer, successor.frame_size, successor.frames, successor._times,
         successor.layout.rows) = carried
        return successor

    def __enter__(self) -> VideoRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class _EncoderFeed:
    """The H.264 encoder's input, written by a thread of its own.

    Writing a frame into ffmpeg's pipe waits while ffmpeg encodes the ones before; the thread
    does that waiting while the next frame renders (at most :data:`ENCODER_QUEUE` frames
    ahead). Frames keep their order; an encoder that stopped is reported, as an ``OSError``
    naming the video, by the next :meth:`send` or by :meth:`close`.
    """

    def __init__(self, frames: Any, out_path: Path) -> None:
        self._frames = frames  # imageio-ffmpeg's generator, started
        self._out_path = out_path
        self._queue: queue.Queue = queue.Queue(maxsize=ENCODER_QUEUE)
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._feed, name="h264-feed", daemon=True)
        self._thread.start()

    def _feed(self) -> None:
        while (frame := self._queue.get()) is not None:
            if self._error is None:
                try:
                    self._frames.send(frame)  # a C-contiguous array: written without a copy
                except BaseException as exc:  # reported to the caller
                    self._error = exc

    def _check(self) -> None:
        if self._error is not None:
            raise OSError(f"{self._out_path}: the H.264 encoder stopped: {self._error}")

    def send(self, frame: np.ndarray) -> None:
        self._check()
        self._queue.put(frame)

    def close(self) -> None:
        """Write what is queued, finish the file (waits for ffmpeg)."""
        self._queue.put(None)
        self._thread.join()
        self._frames.close()
        self._check()


def _floor_rects(outline: Sequence[Point]) -> list[tuple[float, float, float, float]]:
    """Rectangles ``(x0, y0, x1, y1)`` that tile the plant's outline.

    The grid lines are the outline's corner coordinates, so a rectilinear outline is tiled
    exactly (a slanted edge becomes a staircase); cells are merged along each row.
    """
    xs = sorted({q[0] for q in outline})
    ys = sorted({q[1] for q in outline})
    out = []
    for j in range(len(ys) - 1):
        cy = (ys[j] + ys[j + 1]) / 2
        start = None
        for i in range(len(xs)):
            inside = i < len(xs) - 1 and point_in_polygon((xs[i] + xs[i + 1]) / 2, cy, outline)
            if inside and start is None:
                start = i
            elif not inside and start is not None:
                out.append((xs[start], ys[j], xs[i], ys[j + 1]))
                start = None
    return out
