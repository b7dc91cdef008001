"""The nuScenes map expansion JSON (``maps/expansion/<location>.json``) of the synthetic world.

``NuScenesMap`` needs ``version >= '1.3'``, ``canvas_edge`` and every top-level layer key;
``get_map_mask`` hard-codes the canvas size of the four official maps, so every scene is
put on one of those canvases, each in its own square tile, and all its geometry stays
inside that tile.
"""

from __future__ import annotations

import math

import numpy as np

from .layout import SceneLayout

__all__ = ["LOCATIONS", "CANVAS_EDGE", "MapExpansionBuilder", "tile_centers", "TILE_SPACING_M"]

# Canvas sizes [width, height] in metres of the official maps (as in the devkit's get_map_mask).
CANVAS_EDGE = {
    "boston-seaport": [2979.5, 2118.1],
    "singapore-onenorth": [1585.6, 2025.0],
    "singapore-hollandvillage": [2808.3, 2922.9],
    "singapore-queenstown": [3228.6, 3687.1],
}
LOCATIONS = tuple(CANVAS_EDGE)
TILE_SPACING_M = 400.0
_TILE_MARGIN_M = 205.0

_LAYER_KEYS = (
    "node",
    "line",
    "polygon",
    "drivable_area",
    "road_segment",
    "road_block",
    "lane",
    "ped_crossing",
    "walkway",
    "stop_line",
    "carpark_area",
    "road_divider",
    "lane_divider",
    "traffic_light",
    "lane_connector",
)


def tile_centers(location: str) -> list[tuple[float, float]]:
    """Centres of the scene tiles on ``location``'s canvas (a scene reaches < 200 m from its centre)."""
    w, h = CANVAS_EDGE[location]
    xs = np.arange(_TILE_MARGIN_M, w - _TILE_MARGIN_M + 1e-6, TILE_SPACING_M)
    ys = np.arange(_TILE_MARGIN_M, h - _TILE_MARGIN_M + 1e-6, TILE_SPACING_M)
    return [(float(x), float(y)) for y in ys for x in xs]


class MapExpansionBuilder:
    """Accumulates the map records of the scenes of one location.

    Args:
        location: official map name.
        new_token: a callable returning a fresh 32-hex token (seeded).
    """

    def __init__(self, location: str, new_token):
        self.location = location
        self.new_token = new_token
        self.data: dict = {"version": "1.3", "canvas_edge": list(CANVAS_EDGE[location])}
        for k in _LAYER_KEYS:
            self.data[k] = []
        self.data["arcline_path_3"] = {}
        self.data["connectivity"] = {}

    def _nodes(self, points: np.ndarray) -> list[str]:
        tokens = []
        for x, y in np.asarray(points, dtype=np.float64):
            tok = self.new_token()
            self.data["node"].append({"token": tok, "x": float(x), "y": float(y)})
            tokens.append(tok)
        return tokens

    def _polygon(self, points: np.ndarray) -> str:
        tok = self.new_token()
        self.data["polygon"].append({"token": tok, "exterior_node_tokens": self._nodes(points), "holes": []})
        return tok

    def _line(self, points: np.ndarray) -> str:
        tok = self.new_token()
        self.data["line"].append({"token": tok, "node_tokens": self._nodes(points)})
        return tok

    def add_scene(self, layout: SceneLayout) -> None:
        """Add the map geometry of a *global* layout."""
        keys: dict[str, str] = {}
        by_layer: dict[str, list] = {}
        for p in layout.polygons:
            by_layer.setdefault(p.layer, []).append(p)
        # One drivable-area record per scene, holding all its polygons.
        drivable_tok = self.new_token()
        self.data["drivable_area"].append(
            {
                "token": drivable_tok,
                "polygon_tokens": [self._polygon(p.points) for p in by_layer.get("drivable_area", [])],
            }
        )
        for p in by_layer.get("road_segment", []):
            tok = self.new_token()
            keys[p.key] = tok
            self.data["road_segment"].append(
                {
                    "token": tok,
                    "polygon_token": self._polygon(p.points),
                    "is_intersection": bool(p.attrs.get("is_intersection", False)),
                    "drivable_area_token": drivable_tok,
                }
            )
        for p in by_layer.get("lane", []):
            tok = self.new_token()
            keys[p.key] = tok
            self.data["lane"].append(self._lane_record(tok, p, layout.rotation))
        for p in by_layer.get("ped_crossing", []):
            tok = self.new_token()
            keys[p.key] = tok
            seg = keys.get(p.attrs.get("road_segment", ""), "")
            if not seg:
                seg = self._segment_containing(layout, keys, p.points.mean(axis=0))
            self.data["ped_crossing"].append(
                {"token": tok, "polygon_token": self._polygon(p.points), "road_segment_token": seg}
            )
        for p in by_layer.get("walkway", []):
            self.data["walkway"].append({"token": self.new_token(), "polygon_token": self._polygon(p.points)})
        for p in by_layer.get("stop_line", []):
            pc = keys.get(p.attrs.get("ped_crossing", ""), "")
            self.data["stop_line"].append(
                {
                    "token": self.new_token(),
                    "polygon_token": self._polygon(p.points),
                    "stop_line_type": p.attrs.get("stop_line_type", "PED_CROSSING"),
                    "ped_crossing_tokens": [pc] if pc else [],
                    "traffic_light_tokens": [],
                    "road_block_token": "",
                }
            )
        for p in by_layer.get("carpark_area", []):
            self.data["carpark_area"].append(
                {
                    "token": self.new_token(),
                    "polygon_token": self._polygon(p.points),
                    "orientation": float(layout.rotation + p.attrs.get("orientation", 0.0)),
                    "road_block_token": "",
                }
            )
        for ln in layout.lines:
            line_tok = self._line(ln.points)
            rec = {"token": self.new_token(), "line_token": line_tok}
            if ln.layer == "road_divider":
                rec["road_segment_token"] = self._segment_containing(
                    layout, keys, ln.points[len(ln.points) // 2]
                )
                self.data["road_divider"].append(rec)
            else:
                nodes = self.data["line"][-1]["node_tokens"]
                rec["lane_divider_segments"] = [
                    {"node_token": n, "segment_type": "DOUBLE_DASHED_WHITE"} for n in nodes
                ]
                self.data["lane_divider"].append(rec)

    def _lane_record(self, tok: str, p, rotation: float) -> dict:
        pts = np.asarray(p.points)
        hu, hv = p.attrs.get("heading", (1.0, 0.0))
        yaw = math.atan2(hv, hu) + rotation
        d = np.array([math.cos(yaw), math.sin(yaw)])
        center = pts.mean(axis=0)
        along = (pts - center) @ d
        half = float(along.max())
        start, end = center - d * half, center + d * half
        n = np.array([-d[1], d[0]])
        width = float(((pts - center) @ n).max())
        from_line = self._line(np.array([start - n * width, start + n * width]))
        to_line = self._line(np.array([end - n * width, end + n * width]))
        yaw_p = (yaw + math.pi) % (2 * math.pi) - math.pi
        self.data["arcline_path_3"][tok] = [
            {
                "start_pose": [float(start[0]), float(start[1]), yaw_p],
                "end_pose": [float(end[0]), float(end[1]), yaw_p],
                "shape": "LSR",
                "radius": 999.999,
                "segment_length": [0.0, 2 * half, 0.0],
            }
        ]
        self.data["connectivity"][tok] = {"incoming": [], "outgoing": []}
        return {
            "token": tok,
            "polygon_token": self._polygon(pts),
            "lane_type": "CAR",
            "from_edge_line_token": from_line,
            "to_edge_line_token": to_line,
            "left_lane_divider_segments": [],
            "right_lane_divider_segments": [],
        }

    @staticmethod
    def _segment_containing(layout: SceneLayout, keys: dict, point) -> str:
        x, y = float(point[0]), float(point[1])
        for p in layout.polygons:
            if p.layer != "road_segment" or p.key not in keys:
                continue
            pts = np.asarray(p.points)
            if _inside_convex(pts, x, y):
                return keys[p.key]
        return ""


def _inside_convex(pts: np.ndarray, x: float, y: float) -> bool:
    """Point in a counter-clockwise convex polygon (boundary included)."""
    n = len(pts)
    for i in range(n):
        ax, ay = pts[i]
        bx, by = pts[(i + 1) % n]
        if (bx - ax) * (y - ay) - (by - ay) * (x - ax) < -1e-9:
            return False
    return True
