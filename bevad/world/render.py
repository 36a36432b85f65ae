"""Six-camera OpenCV renderer of the world: ground, markings, shaded 3-D actors, lights, sky.

Every camera image is drawn on its own canvas with ``cv2.fillPoly`` / ``cv2.fillConvexPoly``:

1. a sky gradient (precomputed per camera from each pixel's ray elevation), then a large off-road
   ground quad, so the horizon is where the calibration puts it;
2. the map's ground polygons (:class:`~bevad.logs.records.StaticScene`, z = 0) in list order,
   then painted markings as thin ground quads (solid and dashed lines, stop lines, zebra stripes),
   then kerbs as 15 cm vertical strips;
3. actors as sets of shaded boxes (class-distinct parts and colours), traffic-light heads with
   their lit lamp, stop signs, sorted far to near (painter's algorithm); back faces are culled.

Geometry is exactly :mod:`bevad.geometry`: world -> ego with the ego pose (rear axle), ego ->
camera with the inverse of each ``cam2ego``, pinhole projection with the camera's intrinsics, in
the OpenCV pixel convention (pixel centres at integer ``(u, v)``, as ``cv2.fillPoly`` and
Foxglove/ROS assume). So a box corner projected with the logged calibration lands on the drawn
pixel. Polygons are clipped
against the near plane in 3-D before projection (Sutherland-Hodgman), so geometry that passes
behind the camera is drawn correctly. All vertices of a frame are transformed with one numpy call
per camera, and polygons are culled by distance and by the view frustum before any drawing.

Examples:
    >>> import numpy as np
    >>> from bevad.world.rig import RigConfig, build_rig
    >>> from bevad.logs.records import StaticScene
    >>> road = np.array([[-50.0, -4], [50, -4], [50, 4], [-50, 4]])
    >>> renderer = Renderer(build_rig(RigConfig(width=64, height=32)), StaticScene([(road, "road")]))
    >>> renderer.render(np.zeros(3), [], []).shape
    (6, 32, 64, 3)
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from bevad.geometry import invert_se3, se2_to_se3
from bevad.logs.records import CameraSpec, Frame, ObjectState, StaticScene, TrafficLightState
from bevad.world import meshes

__all__ = ["RenderConfig", "RenderError", "Renderer", "clip_polygon_near"]

log = logging.getLogger(__name__)

_SHIFT = 4  # sub-pixel bits for cv2 polygon filling
_SCALE = float(1 << _SHIFT)
_TILE = 40.0  # m: big ground polygons are cut into tiles so per-frame culling drops most of them

SURFACE_COLOURS: dict[str, tuple[int, int, int]] = {
    "offroad": (96, 112, 72),
    "sidewalk": (152, 150, 142),
    "road": (72, 72, 76),
    "intersection": (76, 76, 80),
    "parking": (88, 88, 94),
    "shoulder": (84, 84, 86),
    "crosswalk": (72, 72, 76),
}
#: style -> (RGB, width m, dash m or None, gap m)
LINE_STYLES: dict[str, tuple[tuple[int, int, int], float, float | None, float]] = {
    "white_solid": ((225, 225, 220), 0.15, None, 0.0),
    "white_dashed": ((225, 225, 220), 0.15, 3.0, 6.0),
    "yellow_solid": ((230, 190, 40), 0.15, None, 0.0),
    "yellow_dashed": ((230, 190, 40), 0.15, 3.0, 6.0),
    "stop_line": ((235, 235, 230), 0.45, None, 0.0),
    "kerb": ((185, 182, 175), 0.15, None, 0.0),
}
KERB_HEIGHT = 0.15


class RenderError(ValueError):
    """Bad renderer input (names the field, what was expected and what arrived)."""


@dataclass
class RenderConfig:
    """Renderer settings.

    Args:
        max_distance: actors and ground polygons farther than this from the ego are skipped, m.
        near: near-plane depth, m; geometry closer to a camera is clipped away.
        ground_extent: half size of the off-road ground quad around the ego, m.
        randomize: draw lighting and colours at random per :meth:`Renderer.randomize` call.
        seed: seed of the first lighting draw when ``randomize`` is on.
    """

    max_distance: float = 120.0
    near: float = 0.1
    ground_extent: float = 600.0
    randomize: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        if self.near <= 0:
            raise RenderError(f"RenderConfig.near must be > 0 m, got {self.near}")
        if self.max_distance <= self.near:
            raise RenderError(
                f"RenderConfig.max_distance must exceed near, got {self.max_distance}"
            )


@dataclass
class _Lighting:
    sun: np.ndarray  # [3] unit vector towards the sun, world
    ambient: float
    diffuse: float
    tint: np.ndarray  # [3] per-channel gain
    sky_horizon: np.ndarray  # [3]
    sky_zenith: np.ndarray  # [3]


def _default_lighting() -> _Lighting:
    sun = np.array([0.4, 0.3, 0.87])
    return _Lighting(
        sun / np.linalg.norm(sun),
        0.55,
        0.45,
        np.ones(3),
        np.array([200.0, 215.0, 230.0]),
        np.array([90.0, 140.0, 205.0]),
    )


def clip_polygon_near(points: np.ndarray, near: float) -> np.ndarray:
    """Clip a polygon in camera coordinates to ``z >= near`` (Sutherland-Hodgman, one plane).

    Args:
        points: ``[K, 3]`` vertices in the OpenCV camera frame, in polygon order.
        near: the near-plane depth.

    Returns:
        ``[K', 3]`` vertices of the clipped polygon (``K' = 0`` when wholly behind the plane).

    Examples:
        >>> tri = np.array([[0.0, 0, -1], [1, 0, 1], [-1, 0, 1]])
        >>> clip_polygon_near(tri, 0.0).round(3).tolist()
        [[0.5, 0.0, 0.0], [1.0, 0.0, 1.0], [-1.0, 0.0, 1.0], [-0.5, 0.0, 0.0]]
    """
    d = points[:, 2] - near
    nxt = np.concatenate([points[1:], points[:1]])
    dn = np.concatenate([d[1:], d[:1]])
    inside = d >= 0
    cross = inside != (dn >= 0)
    denom = np.where(cross, d - dn, 1.0)
    t = np.where(cross, d / denom, 0.0)
    inter = points + t[:, None] * (nxt - points)
    cand = np.stack([points, inter], axis=1)  # per edge i: vertex i, then the crossing of i->i+1
    return cand[np.stack([inside, cross], axis=1)]


def _dashes(xy: np.ndarray, dash: float, gap: float) -> list[np.ndarray]:
    """Cut a polyline ``[K, 2]`` into dash segments ``[2, 2]`` (dash on, gap off)."""
    seg = np.diff(xy, axis=0)
    lens = np.linalg.norm(seg, axis=1)
    cum = np.concatenate([[0.0], np.cumsum(lens)])
    total = cum[-1]
    out = []
    start = 0.0
    while start < total:
        end = min(start + dash, total)
        pts = np.stack(
            [np.interp([start, end], cum, xy[:, 0]), np.interp([start, end], cum, xy[:, 1])], -1
        )
        out.append(pts)
        start += dash + gap
    return out


def _tiles(xy: np.ndarray, tile: float) -> list[np.ndarray]:
    """Cut a polygon ``[K, 2]`` larger than ``tile`` into pieces on a ``tile`` m grid."""
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    if (hi - lo).max() <= tile:
        return [xy]
    import shapely

    poly = shapely.make_valid(shapely.Polygon(xy))
    out = []
    for x0 in np.arange(np.floor(lo[0] / tile) * tile, hi[0], tile):
        for y0 in np.arange(np.floor(lo[1] / tile) * tile, hi[1], tile):
            piece = poly.intersection(shapely.box(x0, y0, x0 + tile, y0 + tile))
            for part in getattr(piece, "geoms", [piece]):
                if part.geom_type != "Polygon" or part.area < 1e-6:
                    continue
                if part.interiors:  # a hole inside one tile: split it once more
                    for sub in _tiles(np.asarray(part.exterior.coords)[:-1], tile / 2):
                        out.append(sub)
                    continue
                out.append(np.asarray(part.exterior.coords)[:-1])
    return out


def _chunks(xy: np.ndarray, max_points: int = 12) -> list[np.ndarray]:
    """Split a polyline (duplicate points dropped) into pieces sharing their end points."""
    keep = np.concatenate([[True], np.linalg.norm(np.diff(xy, axis=0), axis=1) > 1e-6])
    xy = xy[keep]
    if len(xy) < 2:
        return []
    step = max_points - 1
    return [xy[i : i + max_points] for i in range(0, len(xy) - 1, step)]


def _strips(xy: np.ndarray, width: float) -> list[np.ndarray]:
    """A painted line of ``width`` along a polyline as ground polygons ``[2K, 3]`` (~20 m each).

    One polygon per piece instead of one quad per segment: far fewer draw calls per frame.
    """
    out = []
    for piece in _chunks(xy):
        d = np.diff(piece, axis=0)
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        tangent = np.concatenate([d[:1], d[:-1] + d[1:], d[-1:]])
        tangent /= np.maximum(np.linalg.norm(tangent, axis=1, keepdims=True), 1e-9)
        normal = np.stack([-tangent[:, 1], tangent[:, 0]], axis=1) * (width / 2.0)
        ring = np.concatenate([piece + normal, (piece - normal)[::-1]])
        out.append(np.concatenate([ring, np.zeros((len(ring), 1))], axis=1))
    return out


def _ribbons(xy: np.ndarray, height: float) -> list[np.ndarray]:
    """A vertical strip (kerb face) of ``height`` along a polyline, as polygons ``[2K, 3]``."""
    out = []
    for piece in _chunks(xy):
        k = len(piece)
        bottom = np.concatenate([piece, np.zeros((k, 1))], axis=1)
        top = np.concatenate([piece[::-1], np.full((k, 1), height)], axis=1)
        out.append(np.concatenate([bottom, top]))
    return out


def _zebra(poly: np.ndarray) -> list[np.ndarray]:
    """White stripes ``[4, 3]`` across a crosswalk polygon (0.5 m bars, 1 m pitch)."""
    import shapely

    shape = shapely.Polygon(poly)
    if not shape.is_valid or shape.area <= 0:
        return []
    rect = np.asarray(shape.minimum_rotated_rectangle.exterior.coords)[:4]
    e1, e2 = rect[1] - rect[0], rect[2] - rect[1]
    # the long side spans the road: bars run across it, stepping along it
    along, across = (e1, e2) if np.linalg.norm(e1) >= np.linalg.norm(e2) else (e2, e1)
    origin = rect[0] if np.linalg.norm(e1) >= np.linalg.norm(e2) else rect[1]
    length = np.linalg.norm(along)
    u = along / length
    out = []
    for s in np.arange(0.25, length - 0.25, 1.0):
        a, b = origin + u * s, origin + u * min(s + 0.5, length)
        bar = shapely.Polygon([a, b, b + across, a + across]).intersection(shape)
        if bar.geom_type == "Polygon" and bar.area > 0.01:
            xy = np.asarray(bar.exterior.coords)[:-1]
            out.append(np.concatenate([xy, np.zeros((len(xy), 1))], axis=1))
    return out


class Renderer:
    """Draw the six camera images of a frame.

    Args:
        cameras: the rig (intrinsics, ``cam2ego``, size) in rig order; all one size.
        scene: the map's ground polygons and markings, world coordinates.
        config: renderer settings.
    """

    def __init__(
        self, cameras: Sequence[CameraSpec], scene: StaticScene, config: RenderConfig | None = None
    ) -> None:
        if not cameras:
            raise RenderError("Renderer needs at least one CameraSpec")
        sizes = {(c.height, c.width) for c in cameras}
        if len(sizes) != 1:
            raise RenderError(f"all cameras must share one image size, got {sorted(sizes)}")
        self.cameras = list(cameras)
        self.config = config or RenderConfig()
        self.height, self.width = sizes.pop()
        self.K = np.stack([np.asarray(c.intrinsics, float) for c in cameras])  # [C, 3, 3]
        self.cam2ego = np.stack([np.asarray(c.cam2ego, float) for c in cameras])  # [C, 4, 4]
        self.ego2cam = invert_se3(self.cam2ego)
        self._planes = self._frustum_planes()  # [C, 5, 4]
        norms = np.linalg.norm(self._planes[..., :3], axis=-1, keepdims=True)
        self._unit_planes = self._planes / norms  # signed distances, for bounding-sphere culling
        self._prepare_scene(scene)
        self.lighting = _default_lighting()
        self._rng = np.random.default_rng(self.config.seed)
        self._default_lit = True
        if self.config.randomize:
            self.randomize()
        else:
            self._apply_lighting()

    # --- set-up --------------------------------------------------------------------------------
    def _frustum_planes(self) -> np.ndarray:
        """Half-spaces ``a.x + b.y + c.z + d >= 0`` (camera frame): near, left, right, top, bottom."""
        planes = []
        for K in self.K:
            fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
            w, h = self.width, self.height
            planes.append(
                [
                    [0, 0, 1, -self.config.near],
                    # the image spans u in [-0.5, W - 0.5] (pixel centres at integers)
                    [fx, 0, cx + 0.5, 0],
                    [-fx, 0, w - 0.5 - cx, 0],
                    [0, fy, cy + 0.5, 0],
                    [0, -fy, h - 0.5 - cy, 0],
                ]
            )
        return np.asarray(planes, float)

    def _prepare_scene(self, scene: StaticScene) -> None:
        polys, surfaces = [], []
        for i, item in enumerate(scene.polygons):
            xy, surface = item
            xy = np.asarray(xy, float)
            if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 3:
                raise RenderError(
                    f"StaticScene.polygons[{i}]: expected [K>=3, 2] xy, got {xy.shape}"
                )
            if surface not in SURFACE_COLOURS:
                raise RenderError(
                    f"StaticScene.polygons[{i}]: unknown surface {surface!r}; "
                    f"use one of {sorted(SURFACE_COLOURS)}"
                )
            for tile in _tiles(xy, _TILE):
                polys.append(np.concatenate([tile, np.zeros((len(tile), 1))], axis=1))
                surfaces.append(surface)
        marks, mark_styles, kerbs = [], [], []
        for i, item in enumerate(scene.lines):
            xy, style = item
            xy = np.asarray(xy, float)
            if xy.ndim != 2 or xy.shape[1] != 2 or len(xy) < 2:
                raise RenderError(f"StaticScene.lines[{i}]: expected [K>=2, 2] xy, got {xy.shape}")
            if style not in LINE_STYLES:
                raise RenderError(
                    f"StaticScene.lines[{i}]: unknown style {style!r}; use one of {sorted(LINE_STYLES)}"
                )
            _, width, dash, gap = LINE_STYLES[style]
            if style == "kerb":
                kerbs.extend(_ribbons(xy, KERB_HEIGHT))
                continue
            segments = _dashes(xy, dash, gap) if dash else [xy]
            for seg in segments:
                for strip in _strips(seg, width):
                    marks.append(strip)
                    mark_styles.append(style)
        for xy3, surface in zip(polys, surfaces, strict=False):
            if surface == "crosswalk":
                for bar in _zebra(xy3[:, :2]):
                    marks.append(bar)
                    mark_styles.append("white_solid")
        self._surfaces = surfaces
        self._mark_styles = mark_styles
        # Ground polygons and markings share one flat vertex array so a frame transforms them in
        # one call; kerbs are drawn after (vertical).
        groups = polys + marks + kerbs
        self._n_poly, self._n_mark, self._n_kerb = len(polys), len(marks), len(kerbs)
        counts = np.array([len(g) for g in groups], dtype=np.int64)
        self._offsets = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
        self._verts = np.concatenate(groups) if groups else np.zeros((0, 3))
        if groups:
            self._centres = np.stack([g[:, :2].mean(0) for g in groups])
            self._radii = np.array(
                [
                    np.linalg.norm(g[:, :2] - c, axis=1).max()
                    for g, c in zip(groups, self._centres, strict=False)
                ]
            )
        else:
            self._centres, self._radii = np.zeros((0, 2)), np.zeros(0)
        log.debug(
            "scene: %d ground tiles, %d marking strips, %d kerb strips",
            len(polys),
            len(marks),
            len(kerbs),
        )

    def randomize(self, rng: np.random.Generator | int | None = None) -> None:
        """Draw new lighting (sun, ambient, sky, colour tint); call once per episode.

        Args:
            rng: a generator or seed; defaults to the renderer's own seeded stream.
        """
        if rng is None:
            rng = self._rng
        elif not isinstance(rng, np.random.Generator):
            rng = np.random.default_rng(rng)
        az = rng.uniform(0, 2 * np.pi)
        el = rng.uniform(np.radians(20), np.radians(75))
        sun = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        day = rng.uniform(0.75, 1.1)
        self.lighting = _Lighting(
            sun=sun,
            ambient=rng.uniform(0.45, 0.65),
            diffuse=rng.uniform(0.3, 0.5),
            tint=day * rng.uniform(0.92, 1.08, size=3),
            sky_horizon=rng.uniform([180, 190, 200], [225, 230, 240]),
            sky_zenith=rng.uniform([60, 110, 170], [120, 170, 230]),
        )
        self._apply_lighting()
        self._default_lit = False

    def reset_lighting(self) -> None:
        """Back to the fixed default lighting."""
        if not self._default_lit:
            self.lighting = _default_lighting()
            self._apply_lighting()
            self._default_lit = True

    def _apply_lighting(self) -> None:
        lt = self.lighting
        self._tint = lt.tint
        surf = np.array([SURFACE_COLOURS[s] for s in self._surfaces], float).reshape(-1, 3)
        mark = np.array([LINE_STYLES[s][0] for s in self._mark_styles], float).reshape(-1, 3)
        kerb = np.tile(np.array(LINE_STYLES["kerb"][0], float), (self._n_kerb, 1))
        ground_light = lt.ambient + lt.diffuse * max(lt.sun[2], 0.0)
        kerb_light = lt.ambient + 0.5 * lt.diffuse
        cols = np.concatenate([surf * ground_light, mark * ground_light, kerb * kerb_light])
        self._colours = [tuple(int(v) for v in c) for c in np.clip(cols * lt.tint, 0, 255)]
        self._offroad = tuple(
            int(v)
            for v in np.clip(np.array(SURFACE_COLOURS["offroad"]) * ground_light * lt.tint, 0, 255)
        )
        self._background = self._sky()

    def _sky(self) -> np.ndarray:
        """``[C, H, W, 3]`` sky gradient from each pixel ray's elevation (ego frame)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width].astype(float)  # pixel centres
        out = np.empty((len(self.cameras), self.height, self.width, 3), np.uint8)
        lt = self.lighting
        for i, K in enumerate(self.K):
            rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
            rays = rays @ self.cam2ego[i, :3, :3].T
            elev = rays[..., 2] / np.linalg.norm(rays, axis=-1)
            w = np.clip(elev / 0.45, 0.0, 1.0)[..., None]
            out[i] = np.clip(((1 - w) * lt.sky_horizon + w * lt.sky_zenith) * lt.tint, 0, 255)
        return out

    # --- per frame -----------------------------------------------------------------------------
    def render_frame(self, frame: Frame) -> np.ndarray:
        """Images of a :class:`~bevad.logs.records.Frame` (``[N_cam, H, W, 3]`` RGB uint8)."""
        return self.render(frame.ego.pose, frame.objects, frame.traffic_lights)

    def render(
        self,
        ego_pose: np.ndarray,
        objects: Sequence[ObjectState],
        traffic_lights: Sequence[TrafficLightState] = (),
    ) -> np.ndarray:
        """Render every camera.

        Args:
            ego_pose: ``[3]`` world ``(x, y, heading)`` of the rear axle.
            objects: actors and static objects (world boxes).
            traffic_lights: signal heads with their state.

        Returns:
            ``[N_cam, H, W, 3]`` RGB uint8 images, rig order.
        """
        pose = np.asarray(ego_pose, float)
        if pose.shape != (3,) or not np.isfinite(pose).all():
            raise RenderError(f"ego_pose must be a finite [3] (x, y, heading), got {pose!r}")
        world2cam = self.ego2cam @ invert_se3(se2_to_se3(pose))  # [C, 4, 4]
        cam_centres = (se2_to_se3(pose) @ self.cam2ego)[:, :3, 3]  # [C, 3] world
        images = self._background.copy()
        self._draw_ground(images, pose, world2cam)
        faces = self._actor_faces(pose, objects, traffic_lights)
        if faces is not None:
            self._draw_faces(images, world2cam, cam_centres, faces)
        return images

    def _project(self, cam_pts: np.ndarray, cam: int) -> np.ndarray:
        """Camera points ``[..., 3]`` (z > 0) -> fixed-point pixel coords ``[..., 2]`` int32."""
        z = np.maximum(cam_pts[..., 2:3], 1e-6)
        uv = (cam_pts @ self.K[cam, :2].T) / z  # OpenCV: pixel centres at integers, as cv2 fills
        return np.clip(np.rint(uv * _SCALE), -(2**28), 2**28).astype(np.int32)

    def _fill(self, img, cam_pts, cam, colour, convex) -> None:
        if len(cam_pts) < 3:
            return
        pix = self._project(cam_pts, cam)
        if convex:
            cv2.fillConvexPoly(img, pix, colour, lineType=cv2.LINE_8, shift=_SHIFT)
        else:
            cv2.fillPoly(img, [pix], colour, lineType=cv2.LINE_8, shift=_SHIFT)

    def _draw_ground(self, images, pose, world2cam) -> None:
        near = self.config.near
        e = self.config.ground_extent
        quad = np.array([[-e, -e, 0], [e, -e, 0], [e, e, 0], [-e, e, 0]], float)
        quad[:, :2] += pose[:2]
        # distance cull against the ego (bounding circles)
        dist = np.linalg.norm(self._centres - pose[:2], axis=1) - self._radii
        keep = np.flatnonzero(dist <= self.config.max_distance)
        centres = np.concatenate([self._centres[keep], np.zeros((len(keep), 1))], axis=1)
        counts_all = np.diff(self._offsets)
        for c in range(len(self.cameras)):
            img = images[c]
            R, t = world2cam[c, :3, :3], world2cam[c, :3, 3]
            self._fill(img, clip_polygon_near(quad @ R.T + t, near), c, self._offroad, True)
            if not len(keep):
                continue
            # frustum cull with bounding spheres, then per-vertex work for the survivors only
            sd = (centres @ R.T + t) @ self._unit_planes[c, :, :3].T + self._unit_planes[c, :, 3]
            sel = keep[(sd >= -self._radii[keep, None]).all(axis=1)]
            if not len(sel):
                continue
            counts = counts_all[sel]
            sub_off = np.concatenate([[0], np.cumsum(counts)])
            idx = np.repeat(self._offsets[sel] - sub_off[:-1], counts) + np.arange(sub_off[-1])
            pts = self._verts[idx] @ R.T + t  # [V, 3]
            tests = pts @ self._planes[c, :, :3].T + self._planes[c, :, 3]  # [V, 5]
            vis = (np.maximum.reduceat(tests, sub_off[:-1], axis=0) >= 0).all(axis=1)
            behind = np.minimum.reduceat(tests[:, 0], sub_off[:-1]) < 0
            pix = self._project(pts, c)  # garbage for vertices behind; those polygons are clipped
            bounds = sub_off.tolist()
            colours = self._colours
            for j in np.flatnonzero(vis).tolist():
                a, b = bounds[j], bounds[j + 1]
                if behind[j]:
                    p = clip_polygon_near(pts[a:b], near)
                    if len(p) < 3:
                        continue
                    q = self._project(p, c)
                else:
                    q = pix[a:b]
                cv2.fillPoly(img, [q], colours[sel[j]], cv2.LINE_8, _SHIFT)

    def _actor_faces(self, pose, objects, traffic_lights):
        fb = meshes.FaceBuilder()
        maxd = self.config.max_distance
        light_xy = [np.asarray(tl.position, float)[:2] for tl in traffic_lights]
        for tl in traffic_lights:
            p = np.asarray(tl.position, float)
            if np.hypot(*(p[:2] - pose[:2])) > maxd:
                continue
            if tl.state not in meshes.LAMP_ON:
                raise RenderError(
                    f"traffic light {tl.light_id}: state {tl.state!r}, expected red, yellow or green"
                )
            facing = _light_facing(tl, p)
            meshes.traffic_light(fb, p, tl.state, facing)
        for obj in objects:
            centre = np.asarray(obj.center, float)
            if np.hypot(*(centre[:2] - pose[:2])) > maxd:
                continue
            kind = (obj.kind or "").lower()
            cat = obj.category or ""
            if kind == "traffic_light" or cat.startswith("traffic_light"):
                if any(np.hypot(*(centre[:2] - q)) < 1.5 for q in light_xy):
                    continue  # already drawn from traffic_lights
                state = cat.split(".")[-1] if "." in cat else "red"
                top = centre.copy()
                top[2] = centre[2] + float(obj.size[2]) / 2.0 - 0.5
                meshes.traffic_light(fb, top, state if state in meshes.LAMP_ON else "red", obj.yaw)
                continue
            if kind == "stop_sign" or cat == "traffic_sign.stop":
                meshes.stop_sign(fb, obj)
                continue
            g = fb.new_group(centre)
            tid = int(obj.track_id)
            if kind in ("car", "parked_car", "truck", "bus", "emergency", "vehicle", "van") or (
                cat == "vehicle" and kind not in ("cyclist", "pedestrian")
            ):
                meshes.vehicle(fb, g, obj, meshes.CAR_PALETTE[tid % len(meshes.CAR_PALETTE)], kind)
            elif kind in ("pedestrian", "person") or cat == "person":
                meshes.person(
                    fb, g, obj, meshes.SHIRT_PALETTE[tid % len(meshes.SHIRT_PALETTE)], cyclist=False
                )
            elif kind in ("cyclist", "bicycle", "bike") or cat == "bike":
                meshes.person(fb, g, obj, None, cyclist=True)
            else:
                meshes.static_object(fb, g, obj, kind)
        return fb.build()

    def _draw_faces(self, images, world2cam, cam_centres, faces) -> None:
        verts, normals, rgb, emissive, group, centres = faces
        lt = self.lighting
        light = lt.ambient + lt.diffuse * np.clip(normals @ lt.sun, 0.0, 1.0)
        shade = np.where(emissive[:, None], rgb, rgb * light[:, None]) * self._tint
        colours = np.clip(shade, 0, 255).astype(int).tolist()
        centroid = verts[:, :4].mean(axis=1)  # [F, 3]; the padded vertices repeat corner 3
        near = self.config.near
        order_in_group = np.arange(len(verts))
        for c in range(len(self.cameras)):
            facing = np.einsum("fd,fd->f", cam_centres[c] - centroid, normals) > 1e-9
            if not facing.any():
                continue
            R, t = world2cam[c, :3, :3], world2cam[c, :3, 3]
            pts = verts @ R.T + t  # [F, 8, 3]
            tests = pts @ self._planes[c, :, :3].T + self._planes[c, :, 3]  # [F, 8, 5]
            vis = facing & (tests.max(axis=1) >= 0).all(axis=1)
            idx = np.flatnonzero(vis)
            if not len(idx):
                continue
            gdist = np.linalg.norm(centres - cam_centres[c], axis=1)
            # painter's algorithm: far groups first; inside a group, parts in build order
            idx = idx[np.lexsort((order_in_group[idx], -gdist[group[idx]]))]
            behind = (tests[idx, :, 0].min(axis=1) < 0).tolist()
            pix = self._project(pts[idx], c)  # [n, 8, 2]
            img = images[c]
            for n, f in enumerate(idx.tolist()):
                if behind[n]:
                    p = clip_polygon_near(pts[f], near)
                    if len(p) < 3:
                        continue
                    q = self._project(p, c)
                else:
                    q = pix[n]
                cv2.fillConvexPoly(img, q, colours[f], cv2.LINE_8, _SHIFT)


def _light_facing(tl: TrafficLightState, position: np.ndarray) -> float:
    """Yaw the head faces: towards its stop line when known (lamps show on every side anyway)."""
    if tl.stop_line is not None:
        mid = np.asarray(tl.stop_line, float).reshape(-1, 2).mean(axis=0)
        d = mid - position[:2]
        if np.hypot(*d) > 1e-6:
            return float(np.arctan2(d[1], d[0]))
    return 0.0
