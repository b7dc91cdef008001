"""Procedural layout of one synthetic scene: the road map, the traffic, the pedestrians, the distractors.

A scene is laid out in a *local* frame ``(u, v)``: ``u`` runs along the main road, which the
ego drives in the ``+u`` direction from ``u = 0``, and ``v`` to the left of it. Cross roads
run along ``v``. All map geometry is straight (rectangles and straight, densely noded
lines), so no line can leave and re-enter a convex map patch. The layout is then placed on
an official nuScenes map canvas by a rotation and a translation
(:meth:`SceneLayout.to_global`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np

from .objects import (
    SceneObject,
    make_building,
    make_bush,
    make_pedestrian,
    make_pole,
    make_tree,
    make_vehicle,
)

__all__ = ["MapPolygon", "MapLine", "SceneLayout", "VEHICLE_MIXES", "build_layout", "KEYFRAME_INTERVAL_S"]

KEYFRAME_INTERVAL_S = 0.5
# The layout reaches this far around the ego path (metres).
MARGIN_M = 100.0
# Nodes of map lines are at most this far apart.
LINE_NODE_SPACING_M = 2.0
# Objects never closer than this to the ego path are left out.
RELEVANT_RANGE_M = 130.0
# Pedestrians walk on cross-street walkways up to this far from the main road.
PEDESTRIAN_REACH_M = 30.0
# Width of a parking strip along the kerb.
PARKING_STRIP_M = 2.6


@dataclass
class MapPolygon:
    """A polygon of a map layer, ``points [N, 2]`` (counter-clockwise, not closed)."""

    layer: str
    points: np.ndarray
    attrs: dict = field(default_factory=dict)
    key: str = ""


@dataclass
class MapLine:
    """A line of a map layer, ``points [N, 2]`` spaced at most ``LINE_NODE_SPACING_M`` apart."""

    layer: str
    points: np.ndarray
    attrs: dict = field(default_factory=dict)


@dataclass
class Lane:
    """A lane centre line, used to place traffic: ``origin`` + ``s * direction`` for s in [s_min, s_max]."""

    origin: np.ndarray
    direction: np.ndarray
    s_min: float
    s_max: float
    outermost: bool
    polygon_key: str


@dataclass
class SceneLayout:
    """Everything of one scene, in its local ``(u, v)`` frame or, after :meth:`to_global`, the map frame.

    Attributes:
        polygons, lines: map geometry (the map JSON and the ground texture are both made from them).
        paint: extra painted ground marks ``(kind, points [N, 2])``: lane dashes, divider
            stripes, zebra bars, carpark bay lines (all derived from the map geometry).
        objects: annotated objects and unannotated distractors.
        ego_start, ego_heading, ego_speed: the ego's straight motion (see :meth:`ego_pose`).
        extent: ``(u_min, u_max, v_min, v_max)`` of the local frame the layout covers.
        drive_side: 'right' or 'left'.
        description: a nuScenes-style scene description.
    """

    polygons: list[MapPolygon]
    lines: list[MapLine]
    paint: list[tuple[str, np.ndarray]]
    objects: list[SceneObject]
    ego_start: np.ndarray
    ego_heading: float
    ego_speed: float
    extent: tuple[float, float, float, float]
    drive_side: str
    description: str
    divider_color: str
    lanes: list[Lane] = field(default_factory=list)
    origin_xy: np.ndarray = field(default_factory=lambda: np.zeros(2))
    rotation: float = 0.0

    def ego_pose(self, t: float) -> tuple[float, float, float]:
        """Ego ``(x, y, yaw)`` at ``t`` seconds, in this layout's frame."""
        c, s = math.cos(self.ego_heading), math.sin(self.ego_heading)
        d = self.ego_speed * t
        return self.ego_start[0] + c * d, self.ego_start[1] + s * d, self.ego_heading

    def local_to_global_matrix(self) -> np.ndarray:
        """``[3, 3]`` homogeneous 2D transform from the local ``(u, v)`` frame to global ``(x, y)``."""
        c, s = math.cos(self.rotation), math.sin(self.rotation)
        return np.array([[c, -s, self.origin_xy[0]], [s, c, self.origin_xy[1]], [0.0, 0.0, 1.0]])

    def to_global(self, origin_xy, rotation: float) -> SceneLayout:
        """This (local) layout placed on a map: ``global = origin + R(rotation) @ local``."""
        c, s = math.cos(rotation), math.sin(rotation)
        R = np.array([[c, -s], [s, c]])
        o = np.asarray(origin_xy, dtype=np.float64)

        def tf(p):
            return np.asarray(p, dtype=np.float64) @ R.T + o

        return SceneLayout(
            polygons=[MapPolygon(p.layer, tf(p.points), p.attrs, p.key) for p in self.polygons],
            lines=[MapLine(p.layer, tf(p.points), p.attrs) for p in self.lines],
            paint=self.paint,  # the paint stays local: only the ground texture uses it
            objects=[ob.moved_to(tf(ob.start_xy), ob.heading + rotation) for ob in self.objects],
            ego_start=tf(self.ego_start),
            ego_heading=self.ego_heading + rotation,
            ego_speed=self.ego_speed,
            extent=self.extent,
            drive_side=self.drive_side,
            description=self.description,
            divider_color=self.divider_color,
            lanes=self.lanes,
            origin_xy=o,
            rotation=rotation,
        )


def _rect(u0: float, u1: float, v0: float, v1: float) -> np.ndarray:
    """Counter-clockwise rectangle ``[4, 2]``."""
    return np.array([[u0, v0], [u1, v0], [u1, v1], [u0, v1]], dtype=np.float64)


def _dense_line(p0, p1) -> np.ndarray:
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = max(2, int(math.ceil(np.linalg.norm(p1 - p0) / LINE_NODE_SPACING_M)) + 1)
    return p0 + (p1 - p0) * np.linspace(0.0, 1.0, n)[:, None]


def _subtract_intervals(lo: float, hi: float, cuts: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """The parts of ``[lo, hi]`` outside every interval of ``cuts``."""
    pieces = [(lo, hi)]
    for a, b in cuts:
        nxt = []
        for p, q in pieces:
            if b <= p or a >= q:
                nxt.append((p, q))
                continue
            if a > p:
                nxt.append((p, a))
            if b < q:
                nxt.append((b, q))
        pieces = nxt
    return [(p, q) for p, q in pieces if q - p > 1e-6]


def _choice(rng: np.random.Generator, table: dict[str, float]) -> str:
    names = list(table)
    p = np.asarray([table[n] for n in names], dtype=np.float64)
    return names[int(rng.choice(len(names), p=p / p.sum()))]


MOVING_VEHICLES = {
    "vehicle.car": 0.70,
    "vehicle.truck": 0.08,
    "vehicle.bus.rigid": 0.05,
    "vehicle.motorcycle": 0.05,
    "vehicle.emergency.police": 0.03,
    "vehicle.construction": 0.015,
    "vehicle.emergency.ambulance": 0.01,
    "vehicle.bicycle": 0.03,
}
PARKED_VEHICLES = {
    "vehicle.car": 0.72,
    "vehicle.truck": 0.08,
    "vehicle.construction": 0.04,
    "vehicle.trailer": 0.04,
    "vehicle.emergency.police": 0.03,
    "vehicle.motorcycle": 0.05,
    "vehicle.bicycle": 0.04,
}


@dataclass(frozen=True)
class VehicleMix:
    """Which vehicles a scene's traffic and kerbs draw, and how often a moving truck tows a trailer."""

    moving: dict
    parked: dict
    towing: float


#: ``WorldConfig.vehicle_mix`` values. ``"nuscenes"`` is the demo world's (cars dominate, as in
#: nuScenes). ``"pon"`` is for PON's multi-class setting (issue 17): the demo world's mix gave no
#: trailer at all in its val split, few construction vehicles and a third of nuScenes' truck share
#: (``benchmarks/pon_class_content.py``), so this mix draws trucks, buses, trailers, construction
#: vehicles and motorcycles several times as often, and trucks tow twice as often; the share of
#: each class is measured in docs/synthetic-world.md.
VEHICLE_MIXES = {
    "nuscenes": VehicleMix(MOVING_VEHICLES, PARKED_VEHICLES, towing=0.3),
    "pon": VehicleMix(
        moving={
            "vehicle.car": 0.44,
            "vehicle.truck": 0.18,
            "vehicle.bus.rigid": 0.10,
            "vehicle.motorcycle": 0.10,
            "vehicle.emergency.police": 0.02,
            "vehicle.construction": 0.08,
            "vehicle.emergency.ambulance": 0.01,
            "vehicle.bicycle": 0.03,
        },
        parked={
            "vehicle.car": 0.42,
            "vehicle.truck": 0.14,
            "vehicle.construction": 0.12,
            "vehicle.trailer": 0.14,
            "vehicle.emergency.police": 0.02,
            "vehicle.motorcycle": 0.12,
            "vehicle.bicycle": 0.04,
        },
        towing=0.6,
    ),
}
PEDESTRIANS = {
    "human.pedestrian.adult": 0.82,
    "human.pedestrian.child": 0.1,
    "human.pedestrian.construction_worker": 0.05,
    "human.pedestrian.police_officer": 0.03,
}


class _Builder:
    """Builds one local layout; a fresh instance per scene."""

    def __init__(
        self, rng: np.random.Generator, duration_s: float, drive_side: str, location: str, mix: VehicleMix
    ):
        self.rng = rng
        self.mix = mix
        self.duration = duration_s
        self.drive_side = drive_side
        self.location = location
        self.polygons: list[MapPolygon] = []
        self.lines: list[MapLine] = []
        self.paint: list[tuple[str, np.ndarray]] = []
        self.objects: list[SceneObject] = []
        self.lanes: list[Lane] = []
        self.counter = 0

    # ---------------------------------------------------------------- helpers
    def key(self, prefix: str) -> str:
        self.counter += 1
        return f"{prefix}{self.counter}"

    def add_polygon(self, layer, pts, **attrs) -> str:
        k = self.key(layer)
        self.polygons.append(MapPolygon(layer, pts, attrs, k))
        return k

    def add_object(self, ob: SceneObject) -> None:
        self.objects.append(ob)


def build_layout(
    rng: np.random.Generator, num_samples: int, location: str, vehicle_mix: str = "nuscenes"
) -> SceneLayout:
    """Lay out one scene in its local frame.

    Args:
        rng: the scene's random generator (the layout is a pure function of its state).
        num_samples: keyframes of the scene, ``KEYFRAME_INTERVAL_S`` apart.
        location: the official nuScenes map name; Singapore drives on the left.
        vehicle_mix: a key of :data:`VEHICLE_MIXES`.
    """
    drive_side = "left" if location.startswith("singapore") else "right"
    duration = max(num_samples - 1, 1) * KEYFRAME_INTERVAL_S
    b = _Builder(rng, duration, drive_side, location, VEHICLE_MIXES[vehicle_mix])

    # ---------------------------------------------------------------- ego motion
    stationary = rng.random() < 0.08
    ego_speed = 0.0 if stationary else float(rng.uniform(3.0, 10.0))
    ego_speed = min(ego_speed, 120.0 / duration)
    travel = ego_speed * duration
    u_min, u_max = -MARGIN_M, travel + MARGIN_M
    v_min, v_max = -MARGIN_M, MARGIN_M

    # ---------------------------------------------------------------- road geometry
    lane_w = float(rng.uniform(3.2, 3.7))
    n_main = 2 if rng.random() < 0.6 else 1
    park_left = PARKING_STRIP_M if rng.random() < 0.45 else 0.0
    park_right = PARKING_STRIP_M if rng.random() < 0.45 else 0.0
    half_lanes = n_main * lane_w
    edge_l, edge_r = half_lanes + park_left, -(half_lanes + park_right)
    walk_w = float(rng.uniform(3.0, 5.0))
    zebra_w = float(rng.uniform(3.0, 4.0))

    cross_roads = []  # (u_c, half width, lanes per direction)
    if rng.random() < 0.85:
        cross_roads.append(float(rng.uniform(22.0, 55.0)) + (0.0 if travel < 30 else rng.uniform(0, 20)))
    if rng.random() < 0.5:
        cross_roads.append(-float(rng.uniform(35.0, 70.0)))
    cross = []
    for u_c in sorted(cross_roads):
        n_c = 2 if rng.random() < 0.35 else 1
        cross.append((u_c, n_c * lane_w, n_c))

    dash_len = 3.0
    dash_gap = float(rng.uniform(4.5, 6.0))
    paint_w = 0.15

    def main_excl(u_c, hc):
        # The main road's lines and lanes stop short of a cross road and its crossings.
        return (u_c - hc - zebra_w - 2.0, u_c + hc + zebra_w + 2.0)

    # Drivable area: the main road, each cross road, the carparks (added below).
    drivable_polys = [_rect(u_min, u_max, edge_r, edge_l)]
    for u_c, hc, _ in cross:
        drivable_polys.append(_rect(u_c - hc, u_c + hc, v_min, v_max))

    # Main road segments (between intersections) and intersections.
    inter_cuts = [(u_c - hc, u_c + hc) for u_c, hc, _ in cross]
    main_pieces = _subtract_intervals(u_min, u_max, inter_cuts)
    seg_keys = []
    for a, c in main_pieces:
        seg_keys.append(b.add_polygon("road_segment", _rect(a, c, edge_r, edge_l), is_intersection=False))
    arm_keys = {}
    for u_c, hc, _ in cross:
        b.add_polygon("road_segment", _rect(u_c - hc, u_c + hc, edge_r, edge_l), is_intersection=True)
        for arm_sign, (v0, v1) in ((1.0, (edge_l, v_max)), (-1.0, (v_min, edge_r))):
            arm_keys[(u_c, arm_sign)] = b.add_polygon(
                "road_segment", _rect(u_c - hc, u_c + hc, v0, v1), is_intersection=False
            )

    # Lanes of the main road, per direction; the +u direction is on the right when driving right.
    plus_sign = -1.0 if drive_side == "right" else 1.0  # side (sign of v) of the +u lanes
    line_pieces = _subtract_intervals(u_min, u_max, [main_excl(u_c, hc) for u_c, hc, _ in cross])
    for a, c in main_pieces:
        for direction in (1.0, -1.0):
            side = plus_sign if direction > 0 else -plus_sign
            for i in range(n_main):
                v_in, v_out = side * i * lane_w, side * (i + 1) * lane_w
                lo, hi = min(v_in, v_out), max(v_in, v_out)
                key = b.add_polygon("lane", _rect(a, c, lo, hi), lane_type="CAR", heading=(direction, 0.0))
                s_lo, s_hi = (a, c) if direction > 0 else (-c, -a)
                b.lanes.append(
                    Lane(
                        np.array([0.0, (lo + hi) / 2]),
                        np.array([direction, 0.0]),
                        s_lo,
                        s_hi,
                        i == n_main - 1,
                        key,
                    )
                )
    for a, c in line_pieces:
        b.lines.append(MapLine("road_divider", _dense_line((a, 0.0), (c, 0.0))))
        for side in (1.0, -1.0):
            for i in range(1, n_main):
                b.lines.append(
                    MapLine("lane_divider", _dense_line((a, side * i * lane_w), (c, side * i * lane_w)))
                )

    # Cross roads: lanes, dividers, zebra crossings, stop lines.
    for u_c, hc, n_c in cross:
        for arm_sign, v_edge, v_far in ((1.0, edge_l, v_max), (-1.0, edge_r, v_min)):
            zebra_near = v_edge + arm_sign * 1.0
            zebra_far = zebra_near + arm_sign * zebra_w
            zlo, zhi = sorted((zebra_near, zebra_far))
            pc_key = b.add_polygon(
                "ped_crossing", _rect(u_c - hc, u_c + hc, zlo, zhi), road_segment=arm_keys[(u_c, arm_sign)]
            )
            # Zebra bars run along the road (v), across the crossing.
            bar_w, bar_gap = 0.5, 0.5
            u = u_c - hc + 0.25
            while u + bar_w <= u_c + hc - 0.15:
                b.paint.append(("white", _rect(u, u + bar_w, zlo + 0.05, zhi - 0.05)))
                u += bar_w + bar_gap
            # Incoming traffic on this arm heads towards the main road (direction -arm_sign along v).
            incoming_heading = (0.0, -arm_sign)
            in_side = _incoming_side(arm_sign, drive_side)
            stop_v0 = zebra_far + arm_sign * 0.5
            stop_v1 = stop_v0 + arm_sign * 0.4
            slo, shi = sorted((stop_v0, stop_v1))
            ulo, uhi = (u_c, u_c + in_side * hc) if in_side > 0 else (u_c + in_side * hc, u_c)
            b.add_polygon(
                "stop_line", _rect(ulo, uhi, slo, shi), stop_line_type="PED_CROSSING", ped_crossing=pc_key
            )
            b.paint.append(("white", _rect(ulo, uhi, slo, shi)))
            # Cross road lanes (per direction) on this arm, from the stop line outwards.
            lane_start = stop_v1 + arm_sign * 0.3
            for direction_sign in (1.0, -1.0):  # +1: incoming (towards main road)
                side = in_side if direction_sign > 0 else -in_side
                heading = incoming_heading if direction_sign > 0 else (0.0, arm_sign)
                for i in range(n_c):
                    u_in, u_out = u_c + side * i * lane_w, u_c + side * (i + 1) * lane_w
                    lo, hi = sorted((u_in, u_out))
                    vlo, vhi = sorted((v_edge, v_far))
                    key = b.add_polygon("lane", _rect(lo, hi, vlo, vhi), lane_type="CAR", heading=heading)
                    # Traffic on cross arms only beyond the stop line.
                    s_near, s_far = abs(lane_start), abs(v_far)
                    b.lanes.append(
                        Lane(
                            np.array([(lo + hi) / 2, 0.0]),
                            np.array(heading, dtype=float),
                            -s_far if direction_sign > 0 else s_near,
                            -s_near if direction_sign > 0 else s_far,
                            i == n_c - 1,
                            key,
                        )
                    )
            line_v0 = lane_start
            b.lines.append(MapLine("road_divider", _dense_line((u_c, line_v0), (u_c, v_far))))
            for side in (1.0, -1.0):
                for i in range(1, n_c):
                    uu = u_c + side * i * lane_w
                    b.lines.append(MapLine("lane_divider", _dense_line((uu, line_v0), (uu, v_far))))
        # Zebra crossings over the main road on the far side of the intersection, sometimes.
        if b.rng.random() < 0.5:
            z0 = u_c + hc + 1.0
            b.add_polygon("ped_crossing", _rect(z0, z0 + zebra_w, edge_r, edge_l), road_segment="main")
            v = edge_r + 0.25
            while v + 0.5 <= edge_l - 0.15:
                b.paint.append(("white", _rect(z0 + 0.05, z0 + zebra_w - 0.05, v, v + 0.5)))
                v += 1.0

    # Painted lines, derived from the map lines.
    divider_color = "yellow" if drive_side == "right" else "white"
    for ln in b.lines:
        p0, p1 = ln.points[0], ln.points[-1]
        d = (p1 - p0) / max(np.linalg.norm(p1 - p0), 1e-9)
        n = np.array([-d[1], d[0]])
        length = float(np.linalg.norm(p1 - p0))
        if ln.layer == "road_divider":
            for off in (-0.16, 0.16):
                q0, q1 = p0 + n * off, p1 + n * off
                b.paint.append((divider_color, _segment_quad(q0, q1, n, paint_w)))
        else:
            s = 0.0
            while s < length:
                e = min(s + dash_len, length)
                b.paint.append(("white", _segment_quad(p0 + d * s, p0 + d * e, n, paint_w)))
                s += dash_len + dash_gap

    # ---------------------------------------------------------------- walkways
    corridor_cuts = [(u_c - hc - walk_w, u_c + hc + walk_w) for u_c, hc, _ in cross]
    walk_strips = _add_walkways(b, (u_min, u_max, v_min, v_max), cross, edge_l, edge_r, walk_w)
    # Walkways belong to nobody's traffic: reserve the roads' kerbs for pedestrians and poles.

    # ---------------------------------------------------------------- carparks
    blocks = []  # (u0, u1, side) stretches of frontage between cross roads
    for a, c in _subtract_intervals(u_min, u_max, corridor_cuts):
        for side in (1.0, -1.0):
            blocks.append((a, c, side))
    carparks = []
    if rng.random() < 0.6:
        candidates = [bl for bl in blocks if bl[1] - bl[0] > 45 and bl[1] > -30 and bl[0] < travel + 40]
        if candidates:
            a, c, side = candidates[int(rng.integers(len(candidates)))]
            length = float(rng.uniform(30.0, min(55.0, c - a - 6)))
            lo_u = max(a + 3, -40.0)
            hi_u = min(c - 3 - length, travel + 30.0)
            if hi_u > lo_u:
                cu0 = float(rng.uniform(lo_u, hi_u))
                depth = float(rng.choice([22.0, 27.5]))
                v_edge = (edge_l if side > 0 else edge_r) + side * walk_w
                vlo, vhi = sorted((v_edge, v_edge + side * depth))
                rect = _rect(cu0, cu0 + length, vlo, vhi)
                b.add_polygon("carpark_area", rect, orientation=0.0)
                drivable_polys.append(rect)
                carparks.append((cu0, cu0 + length, v_edge, side, depth))
    for poly in drivable_polys:
        b.polygons.append(MapPolygon("drivable_area", poly, {}, b.key("drivable_area")))

    # ---------------------------------------------------------------- traffic
    ego_lane = 0 if (n_main == 1 or rng.random() < 0.5) else 1
    ego_v = plus_sign * (ego_lane + 0.5) * lane_w
    _place_main_traffic(b, ego_speed, ego_v, travel, plus_sign)
    _place_parking_strips(b, travel, cross, half_lanes, park_left, park_right, plus_sign, zebra_w)
    _place_cross_traffic(b)
    for cp in carparks:
        _place_carpark(b, *cp)
    _place_pedestrians(b, walk_strips, walk_w, cross, edge_l, edge_r, zebra_w, travel)
    _place_distractors(b, blocks, carparks, walk_strips, walk_w, edge_l, edge_r, travel)

    # Keep what can matter to the ego's sensors; annotated objects first.
    ego_path = (np.array([0.0, ego_v]), np.array([travel, ego_v]))
    kept = [ob for ob in b.objects if _dist_to_path(ob, b.duration, *ego_path) < RELEVANT_RANGE_M]
    kept.sort(key=lambda ob: ob.category is None)

    desc = (
        f"synthetic {location}, {n_main} lane(s) each way, {len(cross)} cross road(s)"
        f"{', carpark' if carparks else ''}, driving on the {drive_side}"
        f"{', ego stopped' if stationary else ''}"
    )
    return SceneLayout(
        polygons=b.polygons,
        lines=b.lines,
        paint=b.paint,
        objects=kept,
        ego_start=np.array([0.0, ego_v]),
        ego_heading=0.0,
        ego_speed=ego_speed,
        extent=(u_min, u_max, v_min, v_max),
        drive_side=drive_side,
        description=desc,
        divider_color=divider_color,
        lanes=b.lanes,
    )


def _add_walkways(b: _Builder, extent, cross, edge_l: float, edge_r: float, walk_w: float) -> list[WalkStrip]:
    """Walkways along both kerbs of the main road (between the cross roads) and of each cross road
    (beyond the main road's walkways), as map polygons and as strips for pedestrians and poles."""
    u_min, u_max, v_min, v_max = extent
    walk_strips: list[WalkStrip] = []
    for a, c in _subtract_intervals(u_min, u_max, [(u_c - hc, u_c + hc) for u_c, hc, _ in cross]):
        for v_edge, out in ((edge_l, 1.0), (edge_r, -1.0)):
            vlo, vhi = sorted((v_edge, v_edge + out * walk_w))
            b.add_polygon("walkway", _rect(a, c, vlo, vhi))
            along, outward = np.array([1.0, 0.0]), np.array([0.0, out])
            walk_strips.append(WalkStrip(np.array([a, v_edge]), along, outward, c - a, (0.0, c - a)))
    for u_c, hc, _ in cross:
        for u_edge, out in ((u_c - hc, -1.0), (u_c + hc, 1.0)):
            ulo, uhi = sorted((u_edge, u_edge + out * walk_w))
            for v0, v1 in ((edge_l + walk_w, v_max), (v_min, edge_r - walk_w)):
                b.add_polygon("walkway", _rect(ulo, uhi, v0, v1))
                # Pedestrians on cross streets stay near the main road (PEDESTRIAN_REACH_M).
                near = (0.0, PEDESTRIAN_REACH_M) if v0 > 0 else (v1 - v0 - PEDESTRIAN_REACH_M, v1 - v0)
                along, outward = np.array([0.0, 1.0]), np.array([out, 0.0])
                walk_strips.append(WalkStrip(np.array([u_edge, v0]), along, outward, v1 - v0, near))
    return walk_strips


def _incoming_side(arm_sign: float, drive_side: str) -> float:
    """Sign of ``u - u_c`` of the lanes that approach the main road on the arm at ``sign(v) = arm_sign``."""
    # The right-hand normal of heading (hx, hy) is (hy, -hx); incoming heading is (0, -arm_sign).
    right = -arm_sign
    return right if drive_side == "right" else -right


def _segment_quad(p0, p1, n, width) -> np.ndarray:
    h = n * width / 2
    return np.array([p0 - h, p1 - h, p1 + h, p0 + h])


def _dist_to_path(ob: SceneObject, duration: float, a: np.ndarray, c: np.ndarray) -> float:
    best = math.inf
    for t in (0.0, duration / 2, duration):
        x, y, _ = ob.pose(t)
        p = np.array([x, y])
        ab = c - a
        s = 0.0 if float(ab @ ab) == 0 else float(np.clip((p - a) @ ab / (ab @ ab), 0.0, 1.0))
        best = min(best, float(np.linalg.norm(p - (a + s * ab))))
    return best


# ------------------------------------------------------------------------------- traffic
EGO_LENGTH_M = 4.8


def _vehicle_attribute(category: str, speed: float, parked: bool) -> str:
    if category in ("vehicle.motorcycle", "vehicle.bicycle"):
        return "cycle.without_rider" if parked else "cycle.with_rider"
    if parked:
        return "vehicle.parked"
    return "vehicle.moving" if speed > 0 else "vehicle.stopped"


def _place_main_traffic(b: _Builder, ego_speed: float, ego_v: float, travel: float, plus_sign: float) -> None:
    """One platoon per main-road lane, all at the lane's speed, so no two vehicles ever overlap.

    The ego drives in the platoon of its lane (at its speed) in a reserved gap.
    """
    rng = b.rng
    seen = set()
    for ln in b.lanes:
        if ln.direction[1] != 0.0:
            continue
        lane_id = (round(float(ln.origin[1]), 6), float(ln.direction[0]))
        if lane_id in seen:  # main lanes are split per road segment; traffic runs along the whole road
            continue
        seen.add(lane_id)
        v = float(ln.origin[1])
        direction = float(ln.direction[0])
        is_ego_lane = abs(v - ego_v) < 1e-6 and direction > 0
        if is_ego_lane:
            speed = ego_speed
        else:
            speed = 0.0 if rng.random() < 0.1 else float(rng.uniform(3.0, 12.0))
        heading = 0.0 if direction > 0 else math.pi
        reserved = (-EGO_LENGTH_M / 2 - 6.0, EGO_LENGTH_M / 2 + 6.0) if is_ego_lane else None
        density = float(rng.uniform(0.25, 1.0))
        u = -95.0 + float(rng.uniform(0, 15))
        while u < travel + 95.0:
            cat = _choice(rng, b.mix.moving)
            if cat == "vehicle.bicycle" and not ln.outermost:
                cat = "vehicle.car"
            unit = [(cat, *make_vehicle(cat, rng, with_rider=True))]
            if cat == "vehicle.truck" and rng.random() < b.mix.towing:
                unit.append(("vehicle.trailer", *make_vehicle("vehicle.trailer", rng)))
            # Along +u the unit is laid out rear first; a towed trailer is behind its truck.
            order = unit[::-1] if direction > 0 else unit
            gap = 0.4
            total = sum(sz[1] for _, sz, _ in order) + gap * (len(order) - 1)
            if reserved is not None and u < reserved[1] and u + total > reserved[0]:
                u = reserved[1]
                continue
            if rng.random() < density:
                x = u
                for c, size, parts in order:
                    b.add_object(
                        SceneObject(
                            c,
                            size,
                            parts,
                            (x + size[1] / 2, v),
                            heading,
                            speed,
                            math.inf,
                            _vehicle_attribute(c, speed, parked=False),
                        )
                    )
                    x += size[1] + gap
            u += (
                total
                + float(rng.uniform(4.0, 20.0))
                + (0.0 if rng.random() < 0.7 else float(rng.uniform(10, 40)))
            )


def _place_parking_strips(
    b: _Builder, travel, cross, half_lanes, park_left, park_right, plus_sign, zebra_w
) -> None:
    """Vehicles parked along the kerb, facing the traffic of their side, with small gaps."""
    rng = b.rng
    for side, width in ((1.0, park_left), (-1.0, park_right)):
        if width <= 0:
            continue
        heading = 0.0 if side == plus_sign else math.pi
        cuts = [(u_c - hc - zebra_w - 6.0, u_c + hc + zebra_w + 6.0) for u_c, hc, _ in cross]
        for a, c in _subtract_intervals(-95.0, travel + 95.0, cuts):
            u = a + float(rng.uniform(0, 6))
            while True:
                cat = _choice(rng, b.mix.parked)
                size, parts = make_vehicle(cat, rng, with_rider=False)
                w, l, _ = size
                if w > width - 0.1:
                    continue  # too wide for the strip: draw another
                if u + l > c:
                    break
                if rng.random() < 0.5:
                    # Inner edge of the box at least 5 cm outside the lanes, outer edge inside the strip.
                    v_in = half_lanes + 0.05
                    off = v_in + w / 2 + float(rng.uniform(0.0, max(0.0, width - w - 0.1)))
                    yaw = heading + float(rng.normal(0, 0.01))
                    b.add_object(
                        SceneObject(
                            cat,
                            size,
                            parts,
                            (u + l / 2, side * off),
                            yaw,
                            0.0,
                            math.inf,
                            _vehicle_attribute(cat, 0.0, parked=True),
                        )
                    )
                u += l + float(rng.uniform(0.8, 4.0))


def _place_cross_traffic(b: _Builder) -> None:
    """A queue stopped at each stop line, and traffic leaving the intersection."""
    rng = b.rng
    for ln in b.lanes:
        if ln.direction[0] != 0.0:
            continue
        heading = math.atan2(ln.direction[1], ln.direction[0])
        if ln.s_max <= 0:  # incoming: s runs towards the main road, the stop line is at s_max
            s = ln.s_max - 0.5
            for _ in range(int(rng.integers(0, 5))):
                cat = _choice(
                    rng,
                    {
                        "vehicle.car": 0.8,
                        "vehicle.truck": 0.1,
                        "vehicle.bus.rigid": 0.04,
                        "vehicle.motorcycle": 0.06,
                    },
                )
                size, parts = make_vehicle(cat, rng)
                center_s = s - size[1] / 2
                if center_s - size[1] / 2 < ln.s_min:
                    break
                _add_lane_vehicle(b, cat, size, parts, ln.origin + ln.direction * center_s, heading, 0.0)
                s = center_s - size[1] / 2 - float(rng.uniform(1.2, 3.5))
        else:
            speed = float(rng.uniform(3.0, 10.0))
            s = ln.s_min + 2.0 + float(rng.uniform(0, 10))
            while s < ln.s_max - 10:
                cat = _choice(rng, {"vehicle.car": 0.85, "vehicle.truck": 0.1, "vehicle.motorcycle": 0.05})
                size, parts = make_vehicle(cat, rng)
                if rng.random() < 0.6:
                    pos = ln.origin + ln.direction * (s + size[1] / 2)
                    _add_lane_vehicle(b, cat, size, parts, pos, heading, speed)
                s += size[1] + float(rng.uniform(6.0, 30.0))


def _add_lane_vehicle(b: _Builder, cat: str, size, parts, pos, heading: float, speed: float) -> None:
    """A vehicle driving (or waiting) along a lane at ``pos``, never stopping on its own."""
    b.add_object(
        SceneObject(
            cat,
            size,
            parts,
            (float(pos[0]), float(pos[1])),
            heading,
            speed,
            math.inf,
            _vehicle_attribute(cat, speed, parked=False),
        )
    )


def _place_carpark(b: _Builder, u0: float, u1: float, v_edge: float, side: float, depth: float) -> None:
    """Rows of bays perpendicular to the road; cars parked nose-in or nose-out, densely."""
    rng = b.rng
    bay_w, bay_d, aisle = 2.6, 5.2, 6.0
    rows = [0.3]  # offsets (from the walkway edge, into the carpark) of each row's near edge
    rows.append(0.3 + bay_d + aisle)
    if depth >= 27:
        rows.append(0.3 + 2 * bay_d + aisle)
    for r_i, off in enumerate(rows):
        v_near = v_edge + side * off
        v_far = v_near + side * bay_d
        # Bay lines.
        u = u0 + 1.0
        while u + bay_w <= u1 - 1.0 + 1e-6:
            lo, hi = sorted((v_near, v_far))
            b.paint.append(("white", _rect(u - 0.06, u + 0.06, lo, hi)))
            if rng.random() < 0.55:
                cat = _choice(rng, {"vehicle.car": 0.92, "vehicle.motorcycle": 0.04, "vehicle.bicycle": 0.04})
                size, parts = make_vehicle(cat, rng, with_rider=False)
                w, l, h = size
                slack_u = max(0.0, (bay_w - w) / 2 - 0.2)
                slack_v = max(0.0, (bay_d - l) / 2 - 0.12)
                cu = u + bay_w / 2 + float(rng.uniform(-slack_u, slack_u))
                cv = (v_near + v_far) / 2 + side * float(rng.uniform(-slack_v, slack_v))
                nose_in = rng.random() < 0.6
                # Heading along +-v; nose-in faces away from the aisle of the first row.
                into = side if (r_i == 0) else -side
                hv = into if nose_in else -into
                yaw = math.atan2(hv, 0.0) + float(rng.normal(0, 0.01))
                b.add_object(
                    SceneObject(
                        cat,
                        size,
                        parts,
                        (cu, cv),
                        yaw,
                        0.0,
                        math.inf,
                        _vehicle_attribute(cat, 0.0, parked=True),
                    )
                )
            u += bay_w
        b.paint.append(("white", _rect(u - 0.06, u + 0.06, *sorted((v_near, v_far)))))


# ------------------------------------------------------------------------------- pedestrians
# Pedestrians come in groups, as on nuScenes' streets: people walking together, standing together at
# a crossing or a stop, and single walkers. GROUP_SIZES are the shares of group sizes (1 = alone).
GROUP_SIZES = {1: 0.5, 2: 0.25, 3: 0.11, 4: 0.07, 5: 0.04, 6: 0.03}
# Centre spacing across (side by side) and along (one behind another) in a walking group: more than
# the widest and longest pedestrian box (0.76 m and 0.79 m after jitter), so boxes never overlap.
ABREAST_M = 0.85
ROW_GAP_M = (1.0, 1.4)
# Standing members may face any way: their centres keep two half box diagonals (2 x 0.55 m) apart.
STANDING_SPACING_M = 1.1
# Walking pedestrians keep this far from the kerb and from the back of the walkway (poles stand at
# 0.35 m from the kerb, tree trunks at 0.45 m from the back); standing ones a half diagonal more.
WALK_KERB_M, WALK_BACK_M = 0.9, 1.12
STAND_KERB_M, STAND_BACK_M = 1.05, 1.26
# How often (per walkway direction) groups walk, and the free walkway between two groups (metres).
WALKING_BAND_SHARE = 0.85
WALKING_GAP_M = (6.0, 50.0)
# Chances of a waiting group at each walkway corner by a crossing, of a stop (a standing group) on
# a main-road walkway near the ego, and of a group on each crossing direction.
CORNER_WAIT_SHARE = 0.6
STOP_SHARE = 0.5
CROSSING_SHARE = 0.55


class WalkStrip(NamedTuple):
    """A straight walkway: ``origin + s along + a outward`` for ``s in [0, length]``, ``a in [0, walk_w]``.

    ``a = 0`` is the kerb; pedestrians stay within ``s in ped_range``.
    """

    origin: np.ndarray
    along: np.ndarray
    outward: np.ndarray
    length: float
    ped_range: tuple[float, float]

    def point(self, s: float, a: float) -> tuple[float, float]:
        p = self.origin + self.along * s + self.outward * a
        return float(p[0]), float(p[1])


def _group_size(rng: np.random.Generator, minimum: int = 1) -> int:
    sizes = [n for n in GROUP_SIZES if n >= minimum]
    p = np.asarray([GROUP_SIZES[n] for n in sizes])
    return sizes[int(rng.choice(len(sizes), p=p / p.sum()))]


def _add_pedestrian(b: _Builder, xy, heading: float, speed: float) -> None:
    cat = _choice(b.rng, PEDESTRIANS)
    size, parts = make_pedestrian(cat, b.rng)
    attr = "pedestrian.moving" if speed > 0 else "pedestrian.standing"
    b.add_object(SceneObject(cat, size, parts, (float(xy[0]), float(xy[1])), heading, speed, math.inf, attr))


def _walking_formation(rng: np.random.Generator, n: int, columns: list[float]) -> list[tuple[float, float]]:
    """``(back, across)`` of ``n`` walkers: side by side over ``columns``, rows one behind another."""
    k = len(columns)
    row_gap = float(rng.uniform(*ROW_GAP_M))
    return [(row_gap * (j // k), columns[j % k]) for j in range(n)]


def _extent(members: list[tuple[float, float]]) -> float:
    """Length along the walk of a formation: its rows plus one pedestrian box (0.8 m)."""
    return max(back for back, _ in members) + 0.8


def _place_walking_group(
    b: _Builder, strip: WalkStrip, s0: float, members, direction: float, travel: float, speed: float
) -> None:
    """Walkers that occupy ``[s0, s0 + extent]`` at one end of their swept stretch ``[s0, s0 + extent +
    travel]`` and walk to the other end over the scene."""
    extent = _extent(members)
    heading = math.atan2(strip.along[1] * direction, strip.along[0] * direction)
    # Walking +s the leader is at the high end at t = 0; walking -s at the low end of the far position.
    lead = s0 + extent - 0.4 if direction > 0 else s0 + travel + 0.4
    for back, across in members:
        _add_pedestrian(b, strip.point(lead - direction * back, across), heading, speed)


def _walking_groups(b: _Builder, strip: WalkStrip, columns, direction, span, reserved) -> None:
    """Groups walking along ``strip`` in one direction over ``columns``, all at the same speed (no
    overtaking), each sweeping a stretch inside ``span`` that misses every ``reserved`` stretch."""
    rng = b.rng
    speed = float(rng.uniform(0.9, 1.6))
    travel = speed * b.duration
    # The first group anywhere within the largest gap, so groups are as frequent at a walkway's start
    # as further along it.
    s = span[0] + float(rng.uniform(0.0, WALKING_GAP_M[1]))
    while True:
        members = _walking_formation(rng, _group_size(rng), columns)
        end = s + _extent(members) + travel
        if end > span[1]:
            return
        clash = [r for r in reserved if r[0] < end and s < r[1]]
        if clash:
            s = max(r[1] for r in clash) + 0.5
            continue
        _place_walking_group(b, strip, s, members, direction, travel, speed)
        s = end + float(rng.uniform(*WALKING_GAP_M))


def _standing_group(b: _Builder, n: int, to_xy, s_range, a_range, facing: float) -> None:
    """Up to ``n`` people standing in the rectangle ``s_range x a_range`` (``to_xy(s, a)``), facing
    about ``facing``, their centres ``STANDING_SPACING_M`` apart (a member that finds no room is left out)."""
    rng = b.rng
    placed: list[tuple[float, float]] = []
    for _ in range(n):
        for _try in range(12):
            p = (float(rng.uniform(*s_range)), float(rng.uniform(*a_range)))
            if all(math.dist(p, q) >= STANDING_SPACING_M for q in placed):
                placed.append(p)
                _add_pedestrian(b, to_xy(*p), facing + float(rng.normal(0.0, 0.6)), 0.0)
                break


def _crossing_ends(strip: WalkStrip, cross) -> list[float]:
    """The ends (``s``) of a main-road walkway that meet a cross road, where its zebra begins."""
    if strip.along[0] != 1.0:
        return []
    u0, u1 = float(strip.origin[0]), float(strip.origin[0]) + strip.length
    ends = []
    for u_c, hc, _ in cross:
        if abs(u0 - (u_c + hc)) < 1e-6:
            ends.append(0.0)
        if abs(u1 - (u_c - hc)) < 1e-6:
            ends.append(strip.length)
    return ends


def _standing_spots(b: _Builder, strip: WalkStrip, walk_w: float, cross, near_ego) -> list[tuple]:
    """Standing groups on a walkway: waiting at its crossing corners and at a stop near the ego.

    Returns the stretches ``(s0, s1)`` they hold (walking groups keep out of them)."""
    rng = b.rng
    a_range = (STAND_KERB_M, walk_w - STAND_BACK_M)
    reserved = []
    for end in _crossing_ends(strip, cross):
        zone = (end - 2.8, end - 0.3) if end > 0 else (0.3, 2.8)
        reserved.append((zone[0] - 0.5, zone[1] + 0.5))
        if rng.random() < CORNER_WAIT_SHARE:
            facing = 0.0 if end > 0 else math.pi  # towards the cross road
            _standing_group(b, _group_size(rng), strip.point, zone, a_range, facing + _yaw(strip.along))
    if strip.along[0] == 1.0 and rng.random() < STOP_SHARE:
        lo = max(strip.ped_range[0] + 4.0, near_ego[0] - float(strip.origin[0]))
        hi = min(strip.ped_range[1] - 9.0, near_ego[1] - float(strip.origin[0]))
        if hi > lo:
            s0 = float(rng.uniform(lo, hi))
            zone = (s0, s0 + float(rng.uniform(3.0, 5.0)))
            reserved.append((zone[0] - 0.5, zone[1] + 0.5))
            _standing_group(b, _group_size(rng, 2), strip.point, zone, a_range, _yaw(-strip.outward))
    return reserved


def _yaw(d) -> float:
    return math.atan2(float(d[1]), float(d[0]))


def _walk_columns(lo: float, hi: float) -> tuple[list[float], list[float]]:
    """Walking columns across ``[lo, hi]``, ``ABREAST_M`` or more apart, split between the two directions."""
    n = max(2, int((hi - lo) / ABREAST_M) + 1)
    cols = [float(a) for a in np.linspace(lo, hi, n)]
    return cols[: n // 2], cols[n // 2 :]


def _place_pedestrians(b: _Builder, strips, walk_w, cross, edge_l, edge_r, zebra_w, travel) -> None:
    """Groups on the walkways (walking both ways, standing at crossing corners and at a stop near the
    ego) and walking over the cross roads' zebras."""
    near_ego = (-30.0, travel + 30.0)
    forward, backward = _walk_columns(WALK_KERB_M, walk_w - WALK_BACK_M)
    for strip in strips:
        lo, hi = strip.ped_range
        if hi - lo < 8.0:
            continue
        reserved = _standing_spots(b, strip, walk_w, cross, near_ego)
        for direction, columns in ((1.0, forward), (-1.0, backward)):
            if b.rng.random() < WALKING_BAND_SHARE:
                _walking_groups(b, strip, columns, direction, (lo + 0.5, hi - 0.5), reserved)
    for u_c, hc, _ in cross:
        for arm_sign, v_edge in ((1.0, edge_l), (-1.0, edge_r)):
            zebra_near = v_edge + arm_sign * 1.0
            band = sorted((zebra_near, zebra_near + arm_sign * zebra_w))
            _crossing_groups(b, u_c, hc, band)


def _crossing_groups(b: _Builder, u_c: float, hc: float, band) -> None:
    """A group walking each way over a zebra ``band`` (its ``v`` range) across the cross road at ``u_c``,
    on the zebra for the whole scene (traffic there waits at the stop line)."""
    rng = b.rng
    plus, minus = _walk_columns(band[0] + 0.45, band[1] - 0.45)
    u0, length = u_c - hc + 0.4, 2 * hc - 0.8
    # The zebra as a strip along u whose "across" coordinate is v itself.
    zebra = WalkStrip(np.array([u0, 0.0]), np.array([1.0, 0.0]), np.array([0.0, 1.0]), length, (0.0, length))
    for direction, columns in ((1.0, plus), (-1.0, minus)):
        if rng.random() >= CROSSING_SHARE:
            continue
        speed = float(rng.uniform(0.9, 1.5))
        travel = speed * b.duration
        members = _walking_formation(rng, _group_size(rng), columns)
        # Drop the last rows until the group and its walk fit on the zebra.
        while members and _extent(members) + travel > length:
            last_row = max(back for back, _ in members)
            members = [m for m in members if m[0] < last_row]
        if not members:
            continue
        s0 = float(rng.uniform(0.0, length - _extent(members) - travel))
        _place_walking_group(b, zebra, s0, members, direction, travel, speed)


def _place_distractors(b: _Builder, blocks, carparks, strips, walk_w, edge_l, edge_r, travel) -> None:
    """Unannotated poles, trees, bushes and buildings (some below, some above 3 m)."""
    rng = b.rng
    ego_lo, ego_hi = -95.0, travel + 95.0
    for origin, along, outward, length, _ in strips:
        # Lamp posts and sign posts at the kerb, trees at the back of the walkway.
        s = float(rng.uniform(2.0, 12.0))
        while s < length - 1.0:
            pos = origin + along * s
            p_kerb = pos + outward * 0.35
            if _in_range(p_kerb, ego_lo, ego_hi):
                kind = rng.random()
                if kind < 0.55:
                    parts = make_pole(rng, float(rng.uniform(5.0, 9.0)), lamp=True)
                    # The lamp arm reaches over the road.
                    heading = math.atan2(-outward[1], -outward[0])
                elif kind < 0.8:
                    parts = make_pole(rng, float(rng.uniform(2.2, 3.3)), lamp=False)
                    heading = math.atan2(outward[1], outward[0])  # the sign's face spans along the walkway
                else:
                    parts = make_pole(rng, float(rng.uniform(0.8, 1.2)), lamp=False)
                    heading = 0.0
                b.add_object(
                    SceneObject(None, (0.3, 0.3, 1.0), parts, (float(p_kerb[0]), float(p_kerb[1])), heading)
                )
            s += float(rng.uniform(10.0, 28.0))
        s = float(rng.uniform(3.0, 15.0))
        while s < length - 2.0:
            pos = origin + along * s + outward * (walk_w - 0.45)
            if _in_range(pos, ego_lo, ego_hi) and not _in_carpark_front(pos, carparks):
                crown = float(min(rng.uniform(1.3, 2.6), walk_w - 0.7))
                trunk = float(rng.uniform(2.3, 4.5)) + 0.45 * crown  # crown bottom above pedestrians' heads
                b.add_object(
                    SceneObject(
                        None,
                        (1.0, 1.0, 1.0),
                        make_tree(rng, trunk, crown),
                        (float(pos[0]), float(pos[1])),
                        0.0,
                    )
                )
            s += float(rng.uniform(8.0, 30.0))

    # Buildings, bushes and low walls behind the walkways, outside carparks.
    for a, c, side in blocks:
        v_edge = (edge_l if side > 0 else edge_r) + side * walk_w
        cuts = [(cp[0] - 1.0, cp[1] + 1.0) for cp in carparks if cp[3] == side]
        for p, q in _subtract_intervals(a + 1.0, c - 1.0, cuts):
            u = p + float(rng.uniform(0, 4))
            while u < q - 4.0:
                length = float(min(rng.uniform(8.0, 35.0), q - u))
                if length < 4.0:
                    break
                if rng.random() < 0.78:
                    setback = float(rng.uniform(0.8, 7.0))
                    depth = float(rng.uniform(8.0, 22.0))
                    r = rng.random()
                    height = (
                        float(rng.uniform(2.2, 2.9))
                        if r < 0.12
                        else float(rng.uniform(4.0, 14.0) if r < 0.7 else rng.uniform(14.0, 40.0))
                    )
                    vc = v_edge + side * (setback + depth / 2)
                    if _in_range((u + length / 2, vc), ego_lo, ego_hi):
                        b.add_object(
                            SceneObject(
                                None,
                                (depth, length, height),
                                make_building(rng, length, depth, height),
                                (u + length / 2, vc),
                                0.0,
                            )
                        )
                        # Sometimes a taller row behind, for the skyline (a lower one would be hidden).
                        h2 = float(rng.uniform(10.0, 45.0))
                        if rng.random() < 0.35 and h2 > height + 6.0:
                            d2 = float(rng.uniform(10.0, 25.0))
                            vc2 = vc + side * (depth / 2 + float(rng.uniform(3.0, 10.0)) + d2 / 2)
                            b.add_object(
                                SceneObject(
                                    None,
                                    (d2, length, h2),
                                    make_building(rng, length, d2, h2),
                                    (u + length / 2, vc2),
                                    0.0,
                                )
                            )
                    if setback > 2.2 and rng.random() < 0.6:
                        br = float(rng.uniform(0.4, min(0.9, setback / 2 - 0.3)))
                        bp = (u + float(rng.uniform(1.0, max(1.5, length - 1.0))), v_edge + side * (br + 0.3))
                        b.add_object(SceneObject(None, (1, 1, 1), make_bush(rng, br), bp, 0.0))
                else:
                    # An open lot with a low wall along the walkway.
                    wall_h = float(rng.uniform(0.7, 1.6))
                    vc = v_edge + side * 0.6
                    b.add_object(
                        SceneObject(
                            None,
                            (0.3, length, wall_h),
                            make_building(rng, length, 0.3, wall_h),
                            (u + length / 2, vc),
                            0.0,
                        )
                    )
                u += length + float(rng.uniform(1.0, 8.0))


def _in_range(p, lo, hi) -> bool:
    return lo <= float(p[0]) <= hi


def _in_carpark_front(pos, carparks) -> bool:
    for u0, u1, v_edge, _side, _depth in carparks:
        if u0 - 1.0 <= pos[0] <= u1 + 1.0 and abs(pos[1] - v_edge) < 3.0:
            return True
    return False
