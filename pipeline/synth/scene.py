"""Procedural street scenes: a street along world x made of planar quads.

A scene is a flat list of convex planar quads (faces) with a material, a
colour, an outward normal and a texture frame; the rasteriser in render.py
draws them. Everything is deterministic given the style and the seed.

Scene frame: x along the street, y left, z up, metres; the road is centred on
y = 0 at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

# Materials: how render.shade textures a face.
GROUND, SIDEWALK, FACADE, ROOF, POLE, TRUNK, FOLIAGE, CAR_BODY, CAR_GLASS, TIRE, GRASS = range(11)

# Town styles (CVGL uses CARLA towns; ours are named the same way). Each key is
# a knob of build_scene; comments say what it shapes.
TOWN_STYLES = {
    "Town01": dict(
        style="downtown",
        lanes=2,                  # driving lanes in total
        lane_width=3.3,           # m
        median=0.0,               # m of raised green median (0: a painted centre line)
        sidewalk=(3.0, 4.5),      # m, range of sidewalk width
        setback=(0.0, 0.5),       # m between sidewalk and facade
        building_length=(10.0, 24.0),
        building_gap=(0.0, 1.0),
        building_height=(14.0, 45.0),
        floor_height=3.2,         # m, window rows
        window_spacing=(1.6, 2.6),
        facade_colors=((150, 140, 130), (120, 120, 128), (170, 150, 120), (95, 90, 88), (185, 180, 170)),
        yard=(110, 110, 112),     # colour of the ground between sidewalk and buildings
        parked_car_spacing=(6.0, 14.0),
        lane_cars=3,              # cars standing in the traffic lanes (the scene is static: every frame
                                  # of an episode sees the same world, so the rig motion is the only motion)
        pole_spacing=(18.0, 26.0),
        tree_spacing=None,        # None: no trees
        center_line=(235, 235, 235),
        sky=((200, 215, 230), (110, 150, 210)),  # horizon, zenith
    ),
    "Town02": dict(
        style="avenue",
        lanes=6, lane_width=3.5, median=3.0, sidewalk=(4.0, 6.0), setback=(2.0, 6.0),
        building_length=(18.0, 40.0), building_gap=(2.0, 8.0), building_height=(8.0, 22.0), floor_height=3.6,
        window_spacing=(2.2, 3.5),
        facade_colors=((200, 190, 170), (160, 170, 180), (210, 200, 190), (140, 120, 100)),
        yard=(125, 120, 115),
        parked_car_spacing=(12.0, 30.0), lane_cars=6, pole_spacing=(25.0, 35.0), tree_spacing=(9.0, 14.0),
        center_line=(240, 200, 40), sky=((215, 220, 225), (130, 165, 215)),
    ),
    "Town03": dict(
        style="suburban",
        lanes=2, lane_width=3.0, median=0.0, sidewalk=(1.5, 2.5), setback=(6.0, 12.0),
        building_length=(8.0, 14.0), building_gap=(6.0, 16.0), building_height=(4.5, 8.0), floor_height=2.8,
        window_spacing=(2.5, 4.0),
        facade_colors=((230, 225, 210), (200, 170, 140), (170, 190, 200), (220, 200, 170), (150, 100, 80)),
        yard=(70, 125, 55),
        parked_car_spacing=(15.0, 40.0), lane_cars=1, pole_spacing=(30.0, 45.0), tree_spacing=(6.0, 12.0),
        center_line=(240, 240, 240), sky=((205, 220, 235), (90, 140, 210)),
    ),
}

# Held-out styles: towns the training never sees (not in the default town list). Each value is a range
# drawn per episode by appearance.draw (a held-out episode is always randomised within its own ranges); the
# ranges lie outside the training randomisation (appearance.TRAIN_RANGES) where the brief asks for it (camera
# height, lane width, floor height, facade saturation, road colour, sky, sun elevation, fog, exposure, noise).
HELDOUT_STYLES = {
    "Town10": dict(
        style="industrial-dusk",
        left_height=(2.3, 3.0),        # m, a truck or bus camera
        lanes=4,
        lane_width=(3.9, 4.3),         # m
        median=0.0,
        sidewalk=(6.0, 9.0),           # m
        setback=(1.0, 5.0),            # m, loading yards
        building_length=(30.0, 60.0),  # m, long low warehouses
        building_gap=(3.0, 12.0),
        building_height=(3.5, 6.0),
        floor_height=4.5,
        window_spacing=(4.0, 6.0),
        facade_hues=(0.0, 0.03, 0.47, 0.52, 0.75, 0.8),   # deep red brick, teal, purple (HSV hue, 0-1)
        facade_saturation=(0.65, 0.9),
        facade_value=(0.25, 0.5),      # dark
        palette_size=(3, 6),
        road=(140.0, 160.0),           # light grey concrete
        yard=(95.0, 120.0),            # grey gravel
        sidewalk_color=(150.0, 175.0),
        center_line=(235, 190, 30),    # yellow double centre line
        center_double=True,
        center_dashed=False,
        sky_horizon=((230, 130, 60), (250, 160, 90)),   # orange
        sky_zenith=((20, 30, 75), (40, 55, 110)),       # dark blue
        sun_elevation_deg=(8.0, 18.0),
        ambient=(0.78, 0.9),           # mostly skylight: the sun is low
        fog_visibility=(120.0, 250.0), # m, always foggy
        exposure=(0.45, 0.6),          # dark
        noise_sigma=(6.0, 9.0),
        parked_car_spacing=(14.0, 35.0), lane_cars=4, pole_spacing=(30.0, 40.0), tree_spacing=None,
    ),
}

PARKING_LANE = 2.4  # m on each side of the driving lanes, where cars park

CAR_COLORS = ((180, 20, 20), (20, 40, 140), (220, 220, 220), (30, 30, 30), (120, 120, 125), (200, 170, 30),
              (30, 110, 60), (90, 30, 90))


@dataclass
class Scene:
    """Faces of a street; (F, ...) arrays, one row per convex planar quad."""
    style: dict
    verts: np.ndarray        # (F,4,3) corners, in order around the quad
    normal: np.ndarray       # (F,3) outward unit normal
    material: np.ndarray     # (F,) int
    color: np.ndarray        # (F,3) float RGB 0-255
    tex_origin: np.ndarray   # (F,3) texture frame origin
    tex_s: np.ndarray        # (F,3) texture axis s (unit, in the face)
    tex_t: np.ndarray        # (F,3) texture axis t (unit, in the face)
    tex_param: np.ndarray    # (F,2) material parameters (e.g. window spacing, floor height)
    seed: int = 0
    road_half_width: float = 0.0
    markings: list = field(default_factory=list)  # (y, width, dashed, rgb) lane lines

    def intersect(self, origin: np.ndarray, direction: np.ndarray) -> tuple[float, int]:
        """Exact nearest hit of one ray with the faces: (distance along direction, face index) or (inf, -1).

        A brute-force oracle for tests, independent of the rasteriser.
        """
        direction = direction / np.linalg.norm(direction)
        denom = self.normal @ direction
        with np.errstate(divide="ignore", invalid="ignore"):
            dist = np.einsum("fk,fk->f", self.normal, self.verts[:, 0] - origin) / denom
        hit = origin + dist[:, None] * direction
        inside = np.isfinite(dist) & (dist > 1e-6)
        for k in range(4):
            edge = self.verts[:, (k + 1) % 4] - self.verts[:, k]
            side = np.einsum("fk,fk->f", np.cross(edge, hit - self.verts[:, k]), self.normal)
            inside &= side >= -1e-9
        if not inside.any():
            return float("inf"), -1
        best = int(np.argmin(np.where(inside, dist, np.inf)))
        return float(dist[best]), best


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of two 3-vectors: np.cross's own formula without its per-call overhead (two calls per quad, some
    2000 per scene: with np.cross, scene building was two thirds of a 48 px render's time)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


class _Builder:
    def __init__(self):
        self.rows = []

    def quad(self, corners, normal, material, color, tex_s=None, param=(0.0, 0.0)):
        corners = np.asarray(corners, np.float64)
        normal = np.asarray(normal, np.float64)
        normal = normal / np.linalg.norm(normal)
        # wind the corners counter-clockwise seen from the front (the normal side)
        if np.dot(_cross(corners[1] - corners[0], corners[2] - corners[0]), normal) < 0:
            corners = corners[::-1].copy()
        s = np.asarray(tex_s if tex_s is not None else corners[1] - corners[0], np.float64)
        s = s - np.dot(s, normal) * normal
        s /= np.linalg.norm(s)
        t = _cross(normal, s)
        origin = corners.min(axis=0) if material in (FACADE,) else corners[0]
        self.rows.append((corners, normal, material, np.asarray(color, np.float64), origin, s, t,
                          np.asarray(param, np.float64)))

    def box(self, lo, hi, materials, color, faces=("+x", "-x", "+y", "-y", "+z"), param=(0.0, 0.0)):
        """Axis-aligned box from lo to hi; materials: one material or a dict face -> material."""
        (x0, y0, z0), (x1, y1, z1) = lo, hi
        spec = {
            "+x": ([(x1, y0, z0), (x1, y1, z0), (x1, y1, z1), (x1, y0, z1)], (1, 0, 0), (0, 1, 0)),
            "-x": ([(x0, y0, z0), (x0, y1, z0), (x0, y1, z1), (x0, y0, z1)], (-1, 0, 0), (0, 1, 0)),
            "+y": ([(x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)], (0, 1, 0), (1, 0, 0)),
            "-y": ([(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1)], (0, -1, 0), (1, 0, 0)),
            "+z": ([(x0, y0, z1), (x1, y0, z1), (x1, y1, z1), (x0, y1, z1)], (0, 0, 1), (1, 0, 0)),
            "-z": ([(x0, y0, z0), (x1, y0, z0), (x1, y1, z0), (x0, y1, z0)], (0, 0, -1), (1, 0, 0)),
        }
        for name in faces:
            corners, normal, tex_s = spec[name]
            material = materials[name] if isinstance(materials, dict) else materials
            self.quad(corners, normal, material, color, tex_s=tex_s, param=param)

    def build(self, style, seed, **extra) -> Scene:
        cols = list(zip(*self.rows))
        return Scene(style=style, verts=np.stack(cols[0]), normal=np.stack(cols[1]),
                     material=np.array(cols[2], np.int32), color=np.stack(cols[3]), tex_origin=np.stack(cols[4]),
                     tex_s=np.stack(cols[5]), tex_t=np.stack(cols[6]), tex_param=np.stack(cols[7]), seed=seed,
                     **extra)


def _spaced(rng, start, stop, spacing):
    x = start + rng.uniform(0, spacing[1])
    while x < stop:
        yield x
        x += rng.uniform(*spacing)


def _car(b: _Builder, rng, x, y, heading_sign=1.0, colors=CAR_COLORS):
    color = colors[rng.integers(len(colors))]
    length, width = rng.uniform(3.8, 4.8), rng.uniform(1.7, 1.95)
    hx, hy = length / 2, width / 2
    b.box((x - hx + 0.3, y - hy + 0.1, 0.0), (x + hx - 0.3, y + hy - 0.1, 0.35), TIRE, (25, 25, 25))
    b.box((x - hx, y - hy, 0.3), (x + hx, y + hy, 1.0), CAR_BODY, color)
    cab = rng.uniform(0.45, 0.6) * length / 2
    off = -0.15 * heading_sign
    glass = {"+x": CAR_GLASS, "-x": CAR_GLASS, "+y": CAR_GLASS, "-y": CAR_GLASS, "+z": CAR_BODY}
    b.box((x + off - cab, y - hy + 0.08, 1.0), (x + off + cab, y + hy - 0.08, rng.uniform(1.45, 1.6)), glass, color)


def build_scene(town: str, seed: int, x_range: tuple[float, float] = (-20.0, 250.0),
                style: dict | None = None) -> Scene:
    """A street of the given town style along x in `x_range` (m), closed by a building row at the far end.

    style: a concrete style (the keys of TOWN_STYLES, plus the optional colour and
    lighting keys that appearance.draw adds) used instead of TOWN_STYLES[town]:
    a randomised or held-out episode's. Without it the town must be in TOWN_STYLES.
    The steps draw from one generator in a fixed order (a seed's street is the same street).
    """
    if style is None:
        if town not in TOWN_STYLES:
            raise ValueError(f"unknown town {town!r}; choose from {sorted(TOWN_STYLES)} (a held-out town, "
                             f"{sorted(HELDOUT_STYLES)}, needs the style that appearance.draw gives it)")
        style = TOWN_STYLES[town]
    st = style
    car_colors = st.get("car_colors", CAR_COLORS)
    rng = np.random.default_rng(seed)
    b = _Builder()
    x_lo, x_hi = x_range
    half = st["lanes"] * st["lane_width"] / 2 + st["median"] / 2 + PARKING_LANE
    sidewalk = rng.uniform(*st["sidewalk"])
    markings = _road(b, st, half, x_lo, x_hi)
    for side in (-1, 1):
        _street_side(b, rng, st, side, half, sidewalk, x_range, car_colors)
    _far_end_and_traffic(b, rng, st, x_hi, car_colors)
    return b.build(dict(st, town=town), seed, road_half_width=half, markings=markings)


def _road(b: _Builder, st: dict, half: float, x_lo: float, x_hi: float) -> list:
    """The ground (road and yards), the median where there is one; returns the painted lines (y, width, dashed,
    colour) that render.shade draws on the road."""
    line_color = st.get("line_color", (235, 235, 235))
    b.quad([(x_lo - 200, -400, 0), (x_hi + 200, -400, 0), (x_hi + 200, 400, 0), (x_lo - 200, 400, 0)], (0, 0, 1),
           GROUND, st["yard"],
           tex_s=(1, 0, 0))
    markings = []
    for side in (-1, 1):
        markings.append((side * (half - PARKING_LANE), 0.15, False, line_color))  # edge lines
        for k in range(1, st["lanes"] // 2):
            markings.append((side * (st["median"] / 2 + k * st["lane_width"]), 0.15, True, line_color))
    if st["median"] == 0:
        dashed = st.get("center_dashed", st["style"] != "downtown")
        if st.get("center_double", False):   # two lines 0.3 m apart (centre to centre)
            markings += [(-0.15, 0.12, dashed, st["center_line"]), (0.15, 0.12, dashed, st["center_line"])]
        else:
            markings.append((0.0, 0.15, dashed, st["center_line"]))
    else:
        b.box((x_lo, -st["median"] / 2, 0), (x_hi, st["median"] / 2, 0.2), SIDEWALK, (140, 140, 135),
              faces=("+y", "-y"))
        b.box((x_lo, -st["median"] / 2 + 0.2, 0), (x_hi, st["median"] / 2 - 0.2, 0.21), GRASS, (70, 120, 50),
              faces=("+z",))
    return markings


def _street_side(b: _Builder, rng: np.random.Generator, st: dict, side: int, half: float, sidewalk: float,
                 x_range: tuple, car_colors) -> None:
    """One side of the street (side -1: right, +1: left): its sidewalk, buildings, parked cars, street lights
    and trees."""
    x_lo, x_hi = x_range
    inner, outer = half, half + sidewalk
    ys = sorted((side * inner, side * outer))
    b.box((x_lo, ys[0], 0), (x_hi, ys[1], 0.15), SIDEWALK, st.get("sidewalk_color", (150, 148, 142)),
          faces=("+z", "-y" if side > 0 else "+y"), param=(rng.uniform(0.4, 0.8), 0.0))
    _buildings(b, rng, st, side, outer, x_lo, x_hi)
    for cx in _spaced(rng, x_lo, x_hi, st["parked_car_spacing"]):
        _car(b, rng, cx, side * (half - PARKING_LANE / 2), heading_sign=-side, colors=car_colors)
    for px in _spaced(rng, x_lo, x_hi, st["pole_spacing"]):
        py = side * (inner + 0.5)
        b.box((px - 0.1, py - 0.1, 0.15), (px + 0.1, py + 0.1, 7.0), POLE, (90, 92, 95))
        arm_end = py - side * 1.8
        ys = sorted((py, arm_end))
        b.box((px - 0.08, ys[0], 6.8), (px + 0.08, ys[1], 7.0), POLE, (90, 92, 95))
        b.box((px - 0.3, arm_end - 0.2, 6.6), (px + 0.3, arm_end + 0.2, 6.8), POLE, (230, 230, 200))
    if st["tree_spacing"] is not None:
        for tx in _spaced(rng, x_lo, x_hi, st["tree_spacing"]):
            ty = side * (outer - 0.9)
            trunk_h = rng.uniform(2.0, 3.5)
            b.box((tx - 0.15, ty - 0.15, 0.15), (tx + 0.15, ty + 0.15, trunk_h), TRUNK, (90, 60, 35))
            r = rng.uniform(1.2, 2.2)
            green = np.array((60, 110, 45)) * rng.uniform(0.7, 1.2)
            b.box((tx - r, ty - r, trunk_h), (tx + r, ty + r, trunk_h + rng.uniform(1.8, 3.5)), FOLIAGE,
                  np.clip(green, 0, 255))


def _buildings(b: _Builder, rng: np.random.Generator, st: dict, side: int, outer: float, x_lo: float,
               x_hi: float) -> None:
    """The row of buildings behind one sidewalk (outer: its far edge's |y|), set back, with gaps."""
    x = x_lo
    while x < x_hi:
        blen = rng.uniform(*st["building_length"])
        setback = rng.uniform(*st["setback"])
        depth = rng.uniform(10.0, 20.0)
        height = rng.uniform(*st["building_height"])
        front = outer + setback
        ys = sorted((side * front, side * (front + depth)))
        color = np.array(st["facade_colors"][rng.integers(len(st["facade_colors"]))]) * rng.uniform(0.85, 1.1)
        spacing = rng.uniform(*st["window_spacing"])
        face_street = "-y" if side > 0 else "+y"
        b.box((x, ys[0], 0), (x + blen, ys[1], height), {face_street: FACADE, "+x": FACADE, "-x": FACADE,
                                                         "+z": ROOF}, np.clip(color, 0, 255),
              faces=(face_street, "+x", "-x", "+z"), param=(spacing, st["floor_height"]))
        x += blen + rng.uniform(*st["building_gap"])


def _far_end_and_traffic(b: _Builder, rng: np.random.Generator, st: dict, x_hi: float, car_colors) -> None:
    """The row of buildings across the far end of the street, and traffic standing in the lanes (never in the
    rig's lane: rig_lateral)."""
    end_color = np.array(st["facade_colors"][rng.integers(len(st["facade_colors"]))])
    b.box((x_hi, -150, 0), (x_hi + 15, 150, rng.uniform(15, 30)), {"-x": FACADE, "+z": ROOF}, end_color,
          faces=("-x", "+z"), param=(rng.uniform(*st["window_spacing"]), st["floor_height"]))
    lane_centres = [s * (st["median"] / 2 + (k + 0.5) * st["lane_width"]) for s in (-1, 1)
                    for k in range(st["lanes"] // 2) if (s, k) != (-1, 0)]
    for _ in range(st["lane_cars"]):
        _car(b, rng, rng.uniform(20, x_hi - 20), lane_centres[rng.integers(len(lane_centres))], colors=car_colors)


def rig_lateral(scene: Scene) -> float:
    """y of the centre of the rig's lane: the right-hand lane next to the centre."""
    return -(scene.style["median"] / 2 + scene.style["lane_width"] / 2)
