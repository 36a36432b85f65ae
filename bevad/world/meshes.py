"""Actors as shaded boxes for the renderer: cars, trucks, emergency vehicles, people, cyclists,
cones, barriers, construction, traffic-light heads and stop signs.

Each builder adds faces (world-frame vertices, an outward normal, an RGB colour, emissive or
not) to a :class:`FaceBuilder` group; :class:`bevad.world.render.Renderer` shades, sorts and
draws them.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "CAR_PALETTE",
    "LAMP_ON",
    "SHIRT_PALETTE",
    "FaceBuilder",
    "person",
    "static_object",
    "stop_sign",
    "traffic_light",
    "vehicle",
]

MAX_VERTICES = 8  # vertices per actor face (quads are padded by repeating the last vertex)

CAR_PALETTE = (
    (170, 30, 35),
    (30, 60, 150),
    (210, 210, 215),
    (35, 35, 38),
    (120, 125, 130),
    (20, 110, 60),
    (200, 150, 40),
    (90, 40, 110),
)
SHIRT_PALETTE = ((200, 60, 60), (50, 140, 200), (230, 200, 60), (60, 170, 90), (240, 240, 240))
GLASS = (45, 55, 70)
LAMP_ON = {"red": (255, 40, 30), "yellow": (255, 200, 20), "green": (40, 255, 110)}
LAMP_OFF = {"red": (70, 25, 22), "yellow": (70, 60, 18), "green": (18, 62, 30)}


def box_corners(center, size, yaw) -> np.ndarray:
    """``[B, 3]`` centres, ``[B, 3]`` sizes, ``[B]`` yaws -> ``[B, 8, 3]`` world corners."""
    signs = np.array(
        [
            [-1, -1, -1],
            [1, -1, -1],
            [1, 1, -1],
            [-1, 1, -1],
            [-1, -1, 1],
            [1, -1, 1],
            [1, 1, 1],
            [-1, 1, 1],
        ],
        dtype=np.float64,
    )
    local = signs[None] * (size[:, None, :] / 2.0)
    c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return np.stack([x, y, local[..., 2]], -1) + center[:, None, :]


# top, front (+x), back (-x), left (+y), right (-y); the bottom face is never seen from above.
_BOX_FACES = np.array([[4, 5, 6, 7], [1, 2, 6, 5], [0, 3, 7, 4], [3, 2, 6, 7], [0, 1, 5, 4]])
_BOX_NORMALS_LOCAL = np.array([[0, 0, 1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)


class FaceBuilder:
    """Collects actor faces (polygons with a normal, colour and sort group) for one frame."""

    def __init__(self) -> None:
        self.box_c: list = []
        self.box_s: list = []
        self.box_yaw: list = []
        self.box_rgb: list = []
        self.box_emissive: list = []
        self.box_group: list = []
        self.extra: list = []  # (verts [k,3], normal [3], rgb, emissive, group)
        self.group_centres: list = []

    def new_group(self, centre) -> int:
        self.group_centres.append(np.asarray(centre, float)[:3])
        return len(self.group_centres) - 1

    def box(self, group, obj_centre, yaw, offset, size, rgb, emissive=False) -> None:
        """A part box: ``offset`` from the object's bottom centre in the object frame."""
        c, s = np.cos(yaw), np.sin(yaw)
        ox, oy, oz = offset
        self.box_c.append(
            (obj_centre[0] + c * ox - s * oy, obj_centre[1] + s * ox + c * oy, oz + size[2] / 2.0)
        )
        self.box_s.append(size)
        self.box_yaw.append(yaw)
        self.box_rgb.append(rgb)
        self.box_emissive.append(emissive)
        self.box_group.append(group)

    def polygon(self, group, verts, normal, rgb, emissive=False) -> None:
        self.extra.append(
            (np.asarray(verts, float), np.asarray(normal, float), rgb, emissive, group)
        )

    def build(self):
        """-> verts [F, 8, 3], normals [F, 3], rgb [F, 3], emissive [F], group [F], centres [G, 3]."""
        parts_v, parts_n = [], []
        rgb, emis, group = [], [], []
        if self.box_c:
            yaw = np.asarray(self.box_yaw, float)
            corners = box_corners(np.asarray(self.box_c, float), np.asarray(self.box_s, float), yaw)
            faces = corners[:, _BOX_FACES]  # [B, 5, 4, 3]
            faces = np.concatenate(
                [faces, np.repeat(faces[:, :, 3:4], MAX_VERTICES - 4, axis=2)], axis=2
            )
            c, s = np.cos(yaw)[:, None], np.sin(yaw)[:, None]
            nl = _BOX_NORMALS_LOCAL[None]
            normals = np.stack(
                [
                    c * nl[..., 0] - s * nl[..., 1],
                    s * nl[..., 0] + c * nl[..., 1],
                    nl[..., 2] + 0 * c,
                ],
                -1,
            )
            parts_v.append(faces.reshape(-1, MAX_VERTICES, 3))
            parts_n.append(normals.reshape(-1, 3))
            rgb.append(np.repeat(np.asarray(self.box_rgb, float), 5, axis=0))
            emis.append(np.repeat(np.asarray(self.box_emissive, bool), 5))
            group.append(np.repeat(np.asarray(self.box_group, int), 5))
        for verts, normal, colour, emissive, g in self.extra:
            pad = np.concatenate([verts, np.repeat(verts[-1:], MAX_VERTICES - len(verts), axis=0)])
            parts_v.append(pad[None])
            parts_n.append(normal[None])
            rgb.append(np.asarray([colour], float))
            emis.append(np.asarray([emissive]))
            group.append(np.asarray([g]))
        if not parts_v:
            return None
        return (
            np.concatenate(parts_v),
            np.concatenate(parts_n),
            np.concatenate(rgb),
            np.concatenate(emis),
            np.concatenate(group),
            np.asarray(self.group_centres, float).reshape(-1, 3),
        )


def vehicle(fb, g, obj, colour, kind) -> None:
    L, W, H = (float(v) for v in obj.size)
    base = obj.center
    yaw = obj.yaw
    bottom = float(obj.center[2]) - H / 2.0
    if kind == "truck":
        fb.box(g, base, yaw, (0.37 * L, 0, bottom), (0.26 * L, W, 0.8 * H), colour)
        fb.box(g, base, yaw, (-0.13 * L, 0, bottom), (0.72 * L, W, H), (205, 205, 198))
        return
    if kind == "bus":
        fb.box(g, base, yaw, (0, 0, bottom), (L, W, 0.6 * H), (205, 70, 45))
        fb.box(g, base, yaw, (0, 0, bottom + 0.6 * H), (L, W, 0.4 * H), GLASS)
        return
    body = (240, 240, 240) if kind == "emergency" else colour
    fb.box(g, base, yaw, (0, 0, bottom), (L, W, 0.55 * H), body)
    cabin_h = 0.33 * H if kind == "emergency" else 0.45 * H
    fb.box(g, base, yaw, (-0.05 * L, 0, bottom + 0.55 * H), (0.55 * L, 0.9 * W, cabin_h), GLASS)
    if kind == "emergency":
        z = bottom + 0.88 * H
        fb.box(g, base, yaw, (0, 0.22 * W, z), (0.12 * L, 0.4 * W, 0.12 * H), (255, 30, 30), True)
        fb.box(g, base, yaw, (0, -0.22 * W, z), (0.12 * L, 0.4 * W, 0.12 * H), (40, 80, 255), True)


def person(fb, g, obj, shirt, cyclist) -> None:
    L, W, H = (float(v) for v in obj.size)
    base, yaw = obj.center, obj.yaw
    bottom = float(obj.center[2]) - H / 2.0
    if cyclist:
        fb.box(g, base, yaw, (0, 0, bottom), (L, 0.25 * W, 0.45 * H), (30, 30, 32))
        fb.box(
            g, base, yaw, (0, 0, bottom + 0.45 * H), (0.35 * L, 0.8 * W, 0.4 * H), (235, 120, 20)
        )
    else:
        fb.box(g, base, yaw, (0, 0, bottom), (0.6 * L, 0.7 * W, 0.45 * H), (40, 45, 90))
        fb.box(g, base, yaw, (0, 0, bottom + 0.45 * H), (L, W, 0.4 * H), shirt)
    fb.box(g, base, yaw, (0, 0, bottom + 0.85 * H), (0.35 * L, 0.5 * W, 0.15 * H), (225, 180, 150))


def static_object(fb, g, obj, kind) -> None:
    L, W, H = (float(v) for v in obj.size)
    base, yaw = obj.center, obj.yaw
    bottom = float(obj.center[2]) - H / 2.0
    if kind == "cone":
        fb.box(g, base, yaw, (0, 0, bottom), (L, W, 0.1 * H), (255, 120, 10))
        fb.box(g, base, yaw, (0, 0, bottom + 0.1 * H), (0.5 * L, 0.5 * W, 0.9 * H), (255, 120, 10))
        fb.box(
            g, base, yaw, (0, 0, bottom + 0.5 * H), (0.52 * L, 0.52 * W, 0.15 * H), (245, 245, 245)
        )
    elif kind == "barrier":
        n = 4  # red/white stripes along the long side, whichever box axis that is
        for i in range(n):
            rgb = (215, 35, 30) if i % 2 == 0 else (240, 240, 240)
            if L >= W:
                fb.box(g, base, yaw, (-L / 2 + (i + 0.5) * L / n, 0, bottom), (L / n, W, H), rgb)
            else:
                fb.box(g, base, yaw, (0, -W / 2 + (i + 0.5) * W / n, bottom), (L, W / n, H), rgb)
    elif kind == "car_door":
        fb.box(g, base, yaw, (0, 0, bottom + 0.3 * H), (L, W, 0.7 * H), (150, 40, 40))
    elif kind == "construction":
        fb.box(g, base, yaw, (0, 0, bottom), (L, W, 0.7 * H), (240, 195, 35))
        fb.box(g, base, yaw, (0, 0, bottom + 0.7 * H), (L, W, 0.3 * H), (30, 30, 30))
    else:
        fb.box(g, base, yaw, (0, 0, bottom), (L, W, H), (140, 135, 120))


def traffic_light(fb, position, state: str, facing: float) -> None:
    """Pole plus a dark head; every side of the head shows three lamps, the active one lit."""
    pos = np.asarray(position, float)
    g = fb.new_group(pos)
    head_h, head_w = 1.0, 0.35
    pole_top = max(float(pos[2]) - head_h / 2.0, 0.1)
    fb.box(g, pos, facing, (0, 0, 0), (0.12, 0.12, pole_top), (70, 70, 72))
    fb.box(g, pos, facing, (0, 0, pole_top), (head_w, head_w, head_h), (28, 28, 30))
    zc = pole_top + head_h / 2.0
    half = 0.11
    for side in range(4):
        ang = facing + side * np.pi / 2.0
        n = np.array([np.cos(ang), np.sin(ang), 0.0])
        t = np.array([-np.sin(ang), np.cos(ang), 0.0])
        centre_xy = pos[:2] + n[:2] * (head_w / 2.0 + 0.01)
        for lamp, dz in (("red", 0.3), ("yellow", 0.0), ("green", -0.3)):
            c = np.array([centre_xy[0], centre_xy[1], zc + dz])
            up = np.array([0.0, 0.0, half])
            quad = [c - t * half - up, c + t * half - up, c + t * half + up, c - t * half + up]
            lit = lamp == state
            fb.polygon(g, quad, n, (LAMP_ON if lit else LAMP_OFF)[lamp], emissive=lit)


def stop_sign(fb, obj) -> None:
    """Pole plus a red octagon facing ``yaw`` (grey on the back)."""
    pos = np.asarray(obj.center, float)
    top = float(pos[2]) + float(obj.size[2]) / 2.0
    g = fb.new_group(pos)
    r = 0.38
    zc = max(top - r, r + 0.3)
    fb.box(g, pos, obj.yaw, (-0.04, 0, 0), (0.06, 0.06, zc), (150, 150, 152))
    n = np.array([np.cos(obj.yaw), np.sin(obj.yaw), 0.0])
    t = np.array([-np.sin(obj.yaw), np.cos(obj.yaw), 0.0])
    ang = np.pi / 8 + np.arange(8) * np.pi / 4
    centre = np.array([pos[0], pos[1], zc])
    octo = centre + np.cos(ang)[:, None] * t * r + np.sin(ang)[:, None] * np.array([0, 0, r])
    fb.polygon(g, octo[::-1], -n, (150, 150, 152))
    fb.polygon(g, octo + n * 0.01, n, (200, 25, 30))
    bar = [
        centre + n * 0.02 + a * t * 0.26 + b * np.array([0, 0, 0.07])
        for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))
    ]
    fb.polygon(g, bar, n, (245, 245, 245))
