"""Helpers shared by the real-data adapters: tracks → windows → :class:`Scenario`.

Every adapter (nuScenes, ScenarioNet, Argoverse 2, DeepScenario) does the same five things with
its own parsing in front: put all agents on one time grid of ``dt`` (:func:`resample_tracks`),
cut windows of ``history_s + future_s`` (:func:`window_starts`), pick target vehicles
(:func:`choose_targets`), gather the map near the target (:class:`LaneGraph`,
:func:`split_lanes`, :func:`drivable_from_geometry`) and build a scenario in a scenario-local frame
(:func:`build_scenario`). This module is the stable API for that; it knows no dataset format.

Frames and units
    Inputs are in the dataset's *global* frame (metres, radians CCW from +x, m/s).
    :func:`build_scenario` translates everything by the target's position at ``current`` so
    that float32 keeps centimetre precision; the translation is ``ScenarioMeta.global_offset``.

Public API (kept stable for the other adapters)
    ``WindowConfig``, ``add_window_arguments(parser)``, ``window_config_from_args(args)``,
    ``Tracks``, ``resample_tracks``, ``velocity_from_positions``, ``window_starts``,
    ``choose_targets``, ``LaneGraph``, ``split_lanes``, ``crop_lanes``, ``infer_successors``,
    ``lanes_union``, ``area_from_edges``, ``scanline_rasterize``, ``drivable_from_geometry``,
    ``target_bounds``, ``build_scenario``, ``drivable_share``, ``collision_free_share``,
    ``parse_kind``.

Typical use::

    cfg = WindowConfig(history_s=2, future_s=6, dt=0.5, stride_s=1)
    xy, yaw, vel, valid = resample_tracks(times, xy_src, yaw_src, valid_src, grid)
    tracks = Tracks(xy, yaw, vel, valid, size, kind, ids, grid)
    pieces = split_lanes(LaneGraph(centerlines, successors), cfg.lane_piece_m, cfg.lane_spacing_m)
    for start in window_starts(len(grid), cfg):
        for target in choose_targets(tracks, start, cfg):
            yield build_scenario(tracks, target, start, cfg, lanes=pieces, area=area,
                                 source="mysource", scenario_id=..., presplit=True)
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
import shapely.affinity
import shapely.geometry as sg
import shapely.ops
import torch
from rectify.geometry.boxes import obb_overlap
from rectify.geometry.raster import (
    DEFAULT_RESOLUTION,
    drivable_lookup,
    pack_bits,
    raster_window,
)
from rectify.scenarios.schema import AgentKind, Scenario, ScenarioMeta

_EPS = 1e-6


# ----------------------------------------------------------------------------------- config
@dataclass(frozen=True)
class WindowConfig:
    """How scenes are cut into scenarios.

    Attributes:
        history_s: seconds of history up to and including "now" (``current = history_s / dt``).
        future_s: seconds of logged future after "now".
        dt: seconds per step of the prepared scenarios.
        stride_s: seconds between the starts of consecutive windows of one scene.
        min_target_travel_m: a vehicle counts as moving (target candidate) when its path over the
            window is at least this long.
        lane_piece_m: long centerlines are cut into pieces of at most this length (metres).
        lane_spacing_m: lane pieces are resampled to points at most this far apart (metres).
        map_margin_m: the map (lanes, drivable area, raster) covers the target's window track
            bounding box plus this margin on each side (metres).
        raster_resolution: metres per drivable-raster cell.
    """

    history_s: float = 2.0
    future_s: float = 6.0
    dt: float = 0.5
    stride_s: float = 1.0
    min_target_travel_m: float = 2.0
    lane_piece_m: float = 30.0
    lane_spacing_m: float = 1.0
    map_margin_m: float = 50.0
    raster_resolution: float = DEFAULT_RESOLUTION

    def __post_init__(self) -> None:
        for name in ("dt", "stride_s", "future_s", "lane_piece_m", "lane_spacing_m", "raster_resolution"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"WindowConfig.{name} must be a positive number, got {v!r}")
        for name in ("history_s", "min_target_travel_m", "map_margin_m"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
                raise ValueError(f"WindowConfig.{name} must be a non-negative number, got {v!r}")
        for name in ("history_s", "future_s", "stride_s"):
            v = getattr(self, name)
            if abs(round(v / self.dt) * self.dt - v) > 1e-6:
                raise ValueError(f"WindowConfig.{name}={v} must be a multiple of dt={self.dt}")

    @property
    def history_steps(self) -> int:
        """Index of "now" in the window (``current``)."""
        return int(round(self.history_s / self.dt))

    @property
    def future_steps(self) -> int:
        return int(round(self.future_s / self.dt))

    @property
    def num_steps(self) -> int:
        """``T`` of a window: history steps, now, future steps."""
        return self.history_steps + 1 + self.future_steps

    @property
    def stride_steps(self) -> int:
        return int(round(self.stride_s / self.dt))

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def add_window_arguments(parser: argparse.ArgumentParser, defaults: WindowConfig | None = None,
                         *, stride: bool = True) -> None:
    """Add ``--history-s --future-s --dt`` (and ``--stride-s``) to an adapter's parser."""
    d = defaults or WindowConfig()
    parser.add_argument("--history-s", type=float, default=d.history_s, help=f"history seconds (default {d.history_s})")
    parser.add_argument("--future-s", type=float, default=d.future_s, help=f"future seconds (default {d.future_s})")
    parser.add_argument("--dt", type=float, default=d.dt, help=f"seconds per step (default {d.dt})")
    if stride:
        parser.add_argument("--stride-s", type=float, default=d.stride_s,
                            help=f"seconds between window starts within a scene (default {d.stride_s})")
    parser.add_argument("--map-margin-m", type=float, default=d.map_margin_m,
                        help=f"map margin around the target's track, metres (default {d.map_margin_m})")


def window_config_from_args(args: argparse.Namespace, defaults: WindowConfig | None = None) -> WindowConfig:
    d = defaults or WindowConfig()
    return WindowConfig(
        history_s=getattr(args, "history_s", d.history_s), future_s=getattr(args, "future_s", d.future_s),
        dt=getattr(args, "dt", d.dt), stride_s=getattr(args, "stride_s", d.stride_s),
        min_target_travel_m=d.min_target_travel_m, lane_piece_m=d.lane_piece_m,
        lane_spacing_m=d.lane_spacing_m, map_margin_m=getattr(args, "map_margin_m", d.map_margin_m),
        raster_resolution=d.raster_resolution)


# ----------------------------------------------------------------------------------- tracks
def parse_kind(name: str) -> AgentKind:
    """Map a dataset's object type to an :class:`AgentKind` (case-insensitive, prefix-based).

    ScenarioNet: VEHICLE, PEDESTRIAN, CYCLIST, TRAFFIC_CONE, TRAFFIC_BARRIER, …; nuScenes
    categories ``vehicle.car``, ``vehicle.bicycle``, ``human.pedestrian.adult``,
    ``movable_object.barrier``, ``animal``; Argoverse 2 ``vehicle``, ``bus``, ``cyclist``, ….
    Unknown types are STATIC (never targets, not counted as collisions by default).
    """
    n = name.lower()
    if n.startswith(("movable_object", "static_object", "traffic_cone", "traffic_barrier", "static")):
        return AgentKind.STATIC
    if any(k in n for k in ("bicycle", "motorcycle", "cyclist", "motorcyclist")):
        return AgentKind.CYCLIST
    if n.startswith(("vehicle", "car", "bus", "truck", "trailer", "construction_vehicle", "school_bus",
                     "box_truck", "vehicular_trailer", "large_vehicle", "articulated_bus", "emergency")):
        return AgentKind.VEHICLE
    if n.startswith(("pedestrian", "human", "animal", "wheelchair", "stroller")):
        return AgentKind.PEDESTRIAN
    return AgentKind.STATIC


@dataclass
class Tracks:
    """All agents of a scene on one time grid, global frame.

    Attributes:
        xy: [A, T, 2] float64, metres, global. Centre positions.
        yaw: [A, T] float64, radians.
        vel: [A, T, 2] float64, m/s.
        valid: [A, T] bool.
        size: [A, 2] float64, metres, ``(length, width)``.
        kind: [A] int64, :class:`AgentKind`.
        ids: A agent ids (strings, e.g. instance tokens).
        times: [T] float64, seconds.
    """

    xy: np.ndarray
    yaw: np.ndarray
    vel: np.ndarray
    valid: np.ndarray
    size: np.ndarray
    kind: np.ndarray
    ids: list[str]
    times: np.ndarray

    @property
    def num_agents(self) -> int:
        return self.xy.shape[0]


def resample_tracks(times_src: np.ndarray, xy: np.ndarray, yaw: np.ndarray, valid: np.ndarray,
                    times_dst: np.ndarray, vel: np.ndarray | None = None,
                    snap_s: float = 1e-3) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Linearly interpolate tracks ``[A, S, …]`` sampled at ``times_src [S]`` onto ``times_dst [T]``.

    A destination step is valid when it lies within ``snap_s`` of a valid source sample (that
    sample is taken as is), or between two *consecutive* valid source samples (interpolated;
    headings through the shortest arc). ``vel`` is interpolated likewise when given, otherwise
    computed from the resampled positions (:func:`velocity_from_positions`).

    Returns: xy [A, T, 2], yaw [A, T], vel [A, T, 2], valid [A, T] bool.
    """
    times_src = np.asarray(times_src, dtype=np.float64)
    times_dst = np.asarray(times_dst, dtype=np.float64)
    a, s = valid.shape
    t = len(times_dst)
    valid = valid.astype(bool)
    # bracketing source index i with times_src[i] <= t < times_src[i+1]
    hi = np.clip(np.searchsorted(times_src, times_dst, side="right"), 1, max(s - 1, 1))
    lo = hi - 1
    if s == 1:
        lo = hi = np.zeros(t, dtype=np.int64)
    t_lo, t_hi = times_src[lo], times_src[hi]
    span = np.where(t_hi - t_lo > _EPS, t_hi - t_lo, 1.0)
    w = np.clip((times_dst - t_lo) / span, 0.0, 1.0)  # [T]
    near_lo = np.abs(times_dst - t_lo) <= snap_s
    near_hi = np.abs(times_dst - t_hi) <= snap_s
    inside = (times_dst >= t_lo - _EPS) & (times_dst <= t_hi + _EPS)
    v_lo, v_hi = valid[:, lo], valid[:, hi]
    take_lo = near_lo[None] & v_lo & ~(near_hi[None] & v_hi & (np.abs(times_dst - t_hi) < np.abs(times_dst - t_lo))[None])
    take_hi = near_hi[None] & v_hi & ~take_lo
    interp = inside[None] & v_lo & v_hi & ~take_lo & ~take_hi
    wv = np.where(take_lo, 0.0, np.where(take_hi, 1.0, w[None]))  # [A, T]
    ok = take_lo | take_hi | interp

    out_xy = xy[:, lo] * (1 - wv[..., None]) + xy[:, hi] * wv[..., None]
    dyaw = np.arctan2(np.sin(yaw[:, hi] - yaw[:, lo]), np.cos(yaw[:, hi] - yaw[:, lo]))
    out_yaw = _wrap(yaw[:, lo] + wv * dyaw)
    if vel is not None:
        out_vel = vel[:, lo] * (1 - wv[..., None]) + vel[:, hi] * wv[..., None]
    else:
        dt = float(np.median(np.diff(times_dst))) if t > 1 else 1.0
        out_vel = velocity_from_positions(out_xy, ok, dt)
    out_xy = np.where(ok[..., None], out_xy, 0.0)
    out_yaw = np.where(ok, out_yaw, 0.0)
    out_vel = np.where(ok[..., None], out_vel, 0.0)
    return out_xy, out_yaw, out_vel, ok


def velocity_from_positions(xy: np.ndarray, valid: np.ndarray, dt: float) -> np.ndarray:
    """Velocity ``[A, T, 2]`` m/s by central differences (one-sided at gaps and ends; 0 if isolated)."""
    valid = valid.astype(bool)
    vel = np.zeros_like(xy, dtype=np.float64)
    prev_ok = np.zeros_like(valid)
    next_ok = np.zeros_like(valid)
    prev_ok[:, 1:] = valid[:, 1:] & valid[:, :-1]
    next_ok[:, :-1] = valid[:, :-1] & valid[:, 1:]
    prev_xy = np.concatenate([xy[:, :1], xy[:, :-1]], axis=1)
    next_xy = np.concatenate([xy[:, 1:], xy[:, -1:]], axis=1)
    both = prev_ok & next_ok
    vel = np.where(both[..., None], (next_xy - prev_xy) / (2 * dt), vel)
    vel = np.where((next_ok & ~both)[..., None], (next_xy - xy) / dt, vel)
    vel = np.where((prev_ok & ~both)[..., None], (xy - prev_xy) / dt, vel)
    return vel


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


def window_starts(num_steps: int, cfg: WindowConfig) -> list[int]:
    """Start indices of the windows of length ``cfg.num_steps`` every ``cfg.stride_steps`` steps."""
    last = num_steps - cfg.num_steps
    return list(range(0, last + 1, cfg.stride_steps)) if last >= 0 else []


def choose_targets(tracks: Tracks, start: int, cfg: WindowConfig,
                   candidates: Sequence[int] | None = None, exclude: Sequence[int] = ()) -> list[int]:
    """Target agents of the window ``[start, start + T)``.

    ``candidates`` (e.g. a file's ``tracks_to_predict``) restricts the choice; otherwise every
    agent is a candidate. A target must be a VEHICLE, valid over the whole window and, when no
    candidates are given, moving (path length ≥ ``cfg.min_target_travel_m``).
    """
    sl = slice(start, start + cfg.num_steps)
    pool = range(tracks.num_agents) if candidates is None else candidates
    out = []
    for i in pool:
        if i in exclude or tracks.kind[i] != AgentKind.VEHICLE or not tracks.valid[i, sl].all():
            continue
        if candidates is None:
            path = np.linalg.norm(np.diff(tracks.xy[i, sl], axis=0), axis=-1).sum()
            if path < cfg.min_target_travel_m:
                continue
        out.append(int(i))
    return out


# ----------------------------------------------------------------------------------- lanes
@dataclass
class LaneGraph:
    """Lane centerlines with connectivity, any frame.

    Attributes:
        centerlines: L polylines ``[N_i, 2]`` metres, in driving direction (N_i ≥ 2).
        successors: pairs ``(i, j)``: lane ``j`` continues lane ``i``.
        neighbors: pairs ``(i, j)``: ``j`` is a left/right neighbour of ``i`` (added symmetric).
        in_intersection: L bools.
        speed_limit: L floats, m/s (0 unknown).
        ids: L ids (strings) — for the caller's bookkeeping.
    """

    centerlines: list[np.ndarray]
    successors: list[tuple[int, int]] = field(default_factory=list)
    neighbors: list[tuple[int, int]] = field(default_factory=list)
    in_intersection: list[bool] | None = None
    speed_limit: list[float] | None = None
    ids: list[str] | None = None

    def __post_init__(self) -> None:
        n = len(self.centerlines)
        if self.in_intersection is None:
            self.in_intersection = [False] * n
        if self.speed_limit is None:
            self.speed_limit = [0.0] * n
        if self.ids is None:
            self.ids = [str(i) for i in range(n)]

    def __len__(self) -> int:
        return len(self.centerlines)

    @classmethod
    def from_ids(cls, centerlines: dict[str, np.ndarray], successors: dict[str, Sequence[str]] | None = None,
                 neighbors: dict[str, Sequence[str]] | None = None, in_intersection: dict[str, bool] | None = None,
                 speed_limit: dict[str, float] | None = None) -> LaneGraph:
        """Build from id-keyed dicts; connections to ids not in ``centerlines`` are dropped."""
        ids = [k for k, v in centerlines.items() if len(v) >= 2]
        index = {k: i for i, k in enumerate(ids)}
        succ = [(index[a], index[b]) for a, bs in (successors or {}).items() if a in index for b in bs if b in index]
        neigh = [(index[a], index[b]) for a, bs in (neighbors or {}).items() if a in index for b in bs if b in index]
        return cls([np.asarray(centerlines[k], dtype=np.float64)[:, :2] for k in ids], succ, neigh,
                   [bool((in_intersection or {}).get(k, False)) for k in ids],
                   [float((speed_limit or {}).get(k, 0.0)) for k in ids], ids)


def _arclength(p: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=-1))])


def _resample_polyline(p: np.ndarray, s0: float, s1: float, spacing: float) -> np.ndarray:
    s = _arclength(p)
    n = max(2, int(math.ceil((s1 - s0) / spacing - 1e-9)) + 1)
    q = np.linspace(s0, s1, n)
    return np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], axis=-1)


def split_lanes(graph: LaneGraph, max_length: float = 30.0, spacing: float = 1.0) -> LaneGraph:
    """Cut centerlines into equal pieces of at most ``max_length`` m, resampled every ≤ ``spacing`` m.

    Connectivity is preserved: piece ``k`` of a lane is followed by piece ``k + 1``; the last piece
    of ``i`` is followed by the first piece of each successor ``j``; pieces of two neighbouring
    lanes are neighbours when their relative arc-length ranges overlap. Duplicate consecutive
    points are dropped; lanes shorter than 1 cm are discarded.
    """
    pieces: list[np.ndarray] = []
    owner: list[int] = []
    frac: list[tuple[float, float]] = []
    first: dict[int, int] = {}
    last: dict[int, int] = {}
    for i, line in enumerate(graph.centerlines):
        p = np.asarray(line, dtype=np.float64)[:, :2]
        keep = np.concatenate([[True], np.linalg.norm(np.diff(p, axis=0), axis=-1) > 1e-6])
        p = p[keep]
        if len(p) < 2:
            continue
        total = _arclength(p)[-1]
        if total < 0.01:
            continue
        k = max(1, int(math.ceil(total / max_length - 1e-9)))
        for m in range(k):
            if m == 0:
                first[i] = len(pieces)
            s0, s1 = total * m / k, total * (m + 1) / k
            pieces.append(_resample_polyline(p, s0, s1, spacing))
            owner.append(i)
            frac.append((m / k, (m + 1) / k))
        last[i] = len(pieces) - 1
    succ = set()
    for idx in range(len(pieces) - 1):
        if owner[idx] == owner[idx + 1]:
            succ.add((idx, idx + 1))
    for a, b in graph.successors:
        if a in last and b in first:
            succ.add((last[a], first[b]))
    by_owner: dict[int, list[int]] = {}
    for idx, o in enumerate(owner):
        by_owner.setdefault(o, []).append(idx)
    neigh = set()
    for a, b in graph.neighbors:
        for pa in by_owner.get(a, []):
            for pb in by_owner.get(b, []):
                lo = max(frac[pa][0], frac[pb][0])
                hi = min(frac[pa][1], frac[pb][1])
                if hi - lo > 1e-9:
                    neigh.add((pa, pb))
                    neigh.add((pb, pa))
    return LaneGraph(pieces, sorted(succ), sorted(neigh),
                     [graph.in_intersection[o] for o in owner], [graph.speed_limit[o] for o in owner],
                     [f"{graph.ids[o]}#{m}" for o, m in zip(owner, _piece_numbers(owner))])


def _piece_numbers(owner: list[int]) -> list[int]:
    out, count = [], {}
    for o in owner:
        out.append(count.get(o, 0))
        count[o] = out[-1] + 1
    return out


def crop_lanes(graph: LaneGraph, bounds: tuple[float, float, float, float]) -> LaneGraph:
    """Keep the lanes with a point inside ``bounds = (minx, miny, maxx, maxy)``, re-indexing edges."""
    minx, miny, maxx, maxy = bounds
    keep = [i for i, p in enumerate(graph.centerlines)
            if ((p[:, 0] >= minx) & (p[:, 0] <= maxx) & (p[:, 1] >= miny) & (p[:, 1] <= maxy)).any()]
    index = {old: new for new, old in enumerate(keep)}
    return LaneGraph([graph.centerlines[i] for i in keep],
                     [(index[a], index[b]) for a, b in graph.successors if a in index and b in index],
                     [(index[a], index[b]) for a, b in graph.neighbors if a in index and b in index],
                     [graph.in_intersection[i] for i in keep], [graph.speed_limit[i] for i in keep],
                     [graph.ids[i] for i in keep])


def infer_successors(centerlines: Sequence[np.ndarray], max_gap: float = 1.0,
                     max_angle: float = math.radians(60)) -> list[tuple[int, int]]:
    """Successor pairs ``(i, j)`` where lane ``j`` starts within ``max_gap`` m of the end of ``i``
    and leaves in a direction within ``max_angle`` of the one ``i`` arrives in (for maps that
    carry no connectivity, such as ScenarioNet's nuScenes conversion)."""
    ends, end_dir, starts, start_dir = [], [], [], []
    for p in centerlines:
        p = np.asarray(p)[:, :2]
        ends.append(p[-1])
        starts.append(p[0])
        end_dir.append(-_direction(p[::-1]))
        start_dir.append(_direction(p))
    if not centerlines:
        return []
    ends_a, starts_a = np.asarray(ends), np.asarray(starts)
    ed, sd = np.asarray(end_dir), np.asarray(start_dir)
    d = np.linalg.norm(ends_a[:, None] - starts_a[None], axis=-1)
    cos = (ed[:, None] * sd[None]).sum(-1)
    ok = (d <= max_gap) & (cos >= math.cos(max_angle))
    np.fill_diagonal(ok, False)
    return [(int(i), int(j)) for i, j in zip(*np.nonzero(ok))]


def _direction(p: np.ndarray) -> np.ndarray:
    """Unit direction at the start of a polyline (first segment longer than 1 cm)."""
    for k in range(1, len(p)):
        v = p[k] - p[0]
        n = np.linalg.norm(v)
        if n > 0.01:
            return v / n
    return np.zeros(2)


# ----------------------------------------------------------------------------------- drivable area
def lanes_union(polygons: Sequence[np.ndarray] = (), centerlines: Sequence[np.ndarray] = (),
                half_width: float = 1.75, close_m: float = 0.5) -> sg.base.BaseGeometry:
    """Union of lane polygons (``[N, 2]`` rings); centerlines without polygons are buffered.

    Crude lane polygons (ScenarioNet's nuScenes conversion) leave slivers between adjacent lanes;
    a morphological closing (grow then shrink by ``close_m``) fills gaps narrower than
    ``2 · close_m`` without moving the outer road boundary."""
    geoms = []
    for ring in polygons:
        ring = np.asarray(ring, dtype=np.float64)[:, :2]
        if len(ring) >= 3:
            g = sg.Polygon(ring)
            if not g.is_valid:
                g = shapely.make_valid(g)
            geoms.append(g)
    for line in centerlines:
        line = np.asarray(line, dtype=np.float64)[:, :2]
        if len(line) >= 2:
            geoms.append(sg.LineString(line).buffer(half_width, cap_style="flat"))
    if not geoms:
        return sg.Polygon()
    union = _polygonal(shapely.union_all(geoms))
    if close_m > 0:
        union = _polygonal(union.buffer(close_m, join_style="mitre").buffer(-close_m, join_style="mitre"))
    return union


def area_from_edges(edges: Sequence[np.ndarray], lane_points: np.ndarray,
                    bounds: tuple[float, float, float, float]) -> sg.base.BaseGeometry:
    """The faces of the arrangement of road-edge polylines (closed by ``bounds``) that contain
    lane centreline points: the drivable area bounded by road edges."""
    box = sg.box(*bounds)
    lines = [sg.LineString(np.asarray(e, dtype=np.float64)[:, :2]) for e in edges if len(e) >= 2]
    arrangement = shapely.union_all([*lines, box.exterior])
    faces = [f for f in shapely.ops.polygonize(arrangement) if f.within(box.buffer(1e-6))]
    if not faces or len(lane_points) == 0:
        return sg.Polygon()
    pts = shapely.points(np.asarray(lane_points)[:, :2])
    keep = [f for f in faces if shapely.contains(f, pts).any()]
    return _polygonal(shapely.union_all(keep)) if keep else sg.Polygon()


def _polygonal(g: sg.base.BaseGeometry) -> sg.base.BaseGeometry:
    if isinstance(g, (sg.Polygon, sg.MultiPolygon)):
        return g
    polys = [p for p in getattr(g, "geoms", []) if isinstance(p, (sg.Polygon, sg.MultiPolygon))]
    return shapely.union_all(polys) if polys else sg.Polygon()


def scanline_rasterize(rings: Sequence[np.ndarray], origin: tuple[float, float], resolution: float,
                       shape: tuple[int, int]) -> np.ndarray:
    """Cells ``[H, W]`` whose centre lies inside the rings under the even-odd rule (exteriors and
    holes alike) — the same cells as :func:`rectify.geometry.raster.rasterize` of the polygons, by a
    scanline fill that costs O(H · edges) instead of a point-in-polygon test per cell."""
    h, w = shape
    cells = np.zeros((h, w + 1), dtype=np.int32)
    if not rings or h == 0 or w == 0:
        return np.zeros((h, w), dtype=bool)
    a = np.concatenate([np.asarray(r, dtype=np.float64) for r in rings])
    b = np.concatenate([np.roll(np.asarray(r, dtype=np.float64), -1, axis=0) for r in rings])
    ys = origin[1] + (np.arange(h) + 0.5) * resolution  # [H] row centres
    lo, hi = np.minimum(a[:, 1], b[:, 1]), np.maximum(a[:, 1], b[:, 1])
    for r0 in range(0, h, 256):  # chunks of rows bound the [rows, edges] temporaries
        y = ys[r0:r0 + 256, None]
        cross = (y >= lo) & (y < hi)  # half-open: a vertex on the scanline counts once
        rr, ee = np.nonzero(cross)
        t = (y[rr, 0] - a[ee, 1]) / (b[ee, 1] - a[ee, 1])
        x = a[ee, 0] + t * (b[ee, 0] - a[ee, 0])
        # first column whose centre is right of the crossing
        col = np.clip(np.ceil((x - origin[0]) / resolution - 0.5), 0, w).astype(np.int64)
        np.add.at(cells, (rr + r0, col), 1)
    return (np.cumsum(cells[:, :w], axis=1) % 2).astype(bool)


def drivable_from_geometry(area: sg.base.BaseGeometry, bounds: tuple[float, float, float, float],
                           offset: np.ndarray, resolution: float = DEFAULT_RESOLUTION,
                           simplify_m: float = 0.05) -> dict[str, np.ndarray]:
    """Clip ``area`` (global frame) to ``bounds`` and give the Scenario's drivable fields, local frame.

    Rings are simplified to within ``simplify_m`` metres (far below the raster cell) so the
    padded ``[G, V, 2]`` polygon tensors stay small.

    Returns ``drivable_polygons [G, V, 2]``, ``drivable_polygons_mask [G, V]``,
    ``drivable_polygons_hole [G]``, ``drivable_bits [H, Wb]``, ``raster_origin [2]``,
    ``raster_resolution``, ``raster_shape [2]`` (rings are exteriors and holes, unclosed).
    """
    offset = np.asarray(offset, dtype=np.float64)
    clipped = _polygonal(area.intersection(sg.box(*bounds))) if not area.is_empty else sg.Polygon()
    local = shapely.affinity.translate(clipped, -offset[0], -offset[1]) if not clipped.is_empty else clipped
    if simplify_m > 0 and not local.is_empty:
        local = _polygonal(local.simplify(simplify_m, preserve_topology=True))
    rings, holes = [], []
    for poly in getattr(local, "geoms", [local]):
        if poly.is_empty:
            continue
        rings.append(np.asarray(poly.exterior.coords)[:-1])
        holes.append(False)
        for interior in poly.interiors:
            rings.append(np.asarray(interior.coords)[:-1])
            holes.append(True)
    if rings:
        v = max(len(r) for r in rings)
        polys = np.zeros((len(rings), v, 2))
        mask = np.zeros((len(rings), v), dtype=bool)
        for g, r in enumerate(rings):
            polys[g, :len(r)] = r
            mask[g, :len(r)] = True
    else:
        polys, mask = np.zeros((1, 3, 2)), np.zeros((1, 3), dtype=bool)
        holes = [False]
    lb = (bounds[0] - offset[0], bounds[1] - offset[1], bounds[2] - offset[0], bounds[3] - offset[1])
    origin, shape = raster_window(lb, resolution)
    cells = scanline_rasterize(rings, origin, resolution, shape)
    return {"drivable_polygons": polys, "drivable_polygons_mask": mask,
            "drivable_polygons_hole": np.asarray(holes, dtype=bool), "drivable_bits": pack_bits(cells),
            "raster_origin": np.asarray(origin), "raster_resolution": np.float32(resolution),
            "raster_shape": np.asarray(shape, dtype=np.int64)}


# ----------------------------------------------------------------------------------- scenario
def target_bounds(tracks: Tracks, target: int, start: int, cfg: WindowConfig) -> tuple[float, float, float, float]:
    """Bounding box of the target's window track plus ``cfg.map_margin_m`` (global frame)."""
    xy = tracks.xy[target, start:start + cfg.num_steps]
    m = cfg.map_margin_m
    return (float(xy[:, 0].min() - m), float(xy[:, 1].min() - m), float(xy[:, 0].max() + m), float(xy[:, 1].max() + m))


def build_scenario(tracks: Tracks, target: int, start: int, cfg: WindowConfig, *, lanes: LaneGraph,
                   area: sg.base.BaseGeometry, source: str, scenario_id: str, map_name: str = "",
                   bounds: tuple[float, float, float, float] | None = None, presplit: bool = False) -> Scenario:
    """One scenario: the window ``[start, start + T)`` of ``tracks`` around ``target``.

    ``lanes`` and ``area`` are in the global frame (uncropped is fine: they are split/cropped to
    ``bounds``, default :func:`target_bounds`; pass ``presplit=True`` with lanes already cut by
    :func:`split_lanes` to skip the split when many windows share one map). Agents with no valid step in the window are
    dropped; the target becomes agent 0. The scenario-local origin is the target's position at
    ``current``, rounded to the centimetre.
    """
    sl = slice(start, start + cfg.num_steps)
    bounds = bounds or target_bounds(tracks, target, start, cfg)
    present = tracks.valid[:, sl].any(1)
    present[target] = True
    order = [target] + [i for i in np.nonzero(present)[0].tolist() if i != target]
    offset = np.round(tracks.xy[target, start + cfg.history_steps], 2)
    valid = tracks.valid[order][:, sl]
    xy = np.where(valid[..., None], tracks.xy[order][:, sl] - offset, 0.0)
    yaw = np.where(valid, tracks.yaw[order][:, sl], 0.0)
    vel = np.where(valid[..., None], tracks.vel[order][:, sl], 0.0)

    pieces = crop_lanes(lanes if presplit else split_lanes(lanes, cfg.lane_piece_m, cfg.lane_spacing_m), bounds)
    n_l = len(pieces)
    if n_l:
        p = max(len(c) for c in pieces.centerlines)
        lane_xy = np.zeros((n_l, p, 2))
        lane_mask = np.zeros((n_l, p), dtype=bool)
        for i, c in enumerate(pieces.centerlines):
            lane_xy[i, :len(c)] = c - offset
            lane_mask[i, :len(c)] = True
    else:  # no lane in reach: zero lanes of 2 (masked) points
        lane_xy, lane_mask = np.zeros((0, 2, 2)), np.zeros((0, 2), dtype=bool)
    succ = np.zeros((n_l, n_l), dtype=bool)
    neigh = np.zeros((n_l, n_l), dtype=bool)
    for a, b in pieces.successors:
        succ[a, b] = True
    for a, b in pieces.neighbors:
        neigh[a, b] = neigh[b, a] = True
    drivable = drivable_from_geometry(area, bounds, offset, cfg.raster_resolution)
    meta = ScenarioMeta(source=source, scenario_id=scenario_id, map_name=map_name,
                        global_offset=(float(offset[0]), float(offset[1])))
    return Scenario.create(
        dt=cfg.dt, meta=meta, xy=xy, yaw=yaw, vel=vel, size=tracks.size[order], valid=valid,
        kind=tracks.kind[order], target=0, current=cfg.history_steps, lanes=lane_xy, lanes_mask=lane_mask,
        lane_in_intersection=np.asarray(pieces.in_intersection, dtype=bool).reshape(n_l),
        lane_speed_limit=np.asarray(pieces.speed_limit, dtype=np.float64).reshape(n_l),
        lane_successors=succ, lane_neighbors=neigh, **drivable)


# ----------------------------------------------------------------------------------- statistics
def drivable_share(scenarios: Sequence[Scenario], kinds: Sequence[int] = (AgentKind.VEHICLE,),
                   target_only: bool = False) -> tuple[float, int]:
    """Share of valid logged positions of agents of ``kinds`` on the drivable raster (inside its
    extent), and the number of positions counted."""
    inside = total = 0
    for s in scenarios:
        b = s if s.is_batched else Scenario.stack([s])
        on = drivable_lookup(b.drivable_bits, b.raster_origin, b.raster_resolution, b.raster_shape, b.xy)
        sel = b.valid & torch.isin(b.kind, torch.tensor(list(kinds)))[..., None]
        ox, oy = b.raster_origin[:, 0, None, None], b.raster_origin[:, 1, None, None]
        res = b.raster_resolution[:, None, None]
        h, w = b.raster_shape[:, 0, None, None], b.raster_shape[:, 1, None, None]
        within = ((b.xy[..., 0] >= ox) & (b.xy[..., 1] >= oy) & (b.xy[..., 0] < ox + w * res) & (b.xy[..., 1] < oy + h * res))
        sel = sel & within
        if target_only:
            tmask = torch.zeros_like(sel)
            tmask[torch.arange(len(b)), b.target] = True
            sel = sel & tmask
        inside += int((on & sel).sum())
        total += int(sel.sum())
    return (inside / total if total else float("nan")), total


def collision_free_share(scenarios: Sequence[Scenario],
                         kinds: Sequence[int] = (AgentKind.VEHICLE, AgentKind.PEDESTRIAN, AgentKind.CYCLIST)) -> float:
    """Share of scenarios whose logged target future box strictly overlaps (``obb_overlap``) no
    valid agent of ``kinds`` at any future step."""
    free = 0
    for s in scenarios:
        t, cur = int(s.target), int(s.current)
        boxes = torch.cat([s.xy, s.size[:, None].expand(-1, s.num_steps, 2), s.yaw[..., None]], -1)  # [A, T, 5]
        hit = obb_overlap(boxes[t:t + 1], boxes)  # [A, T]
        others = s.valid & torch.isin(s.kind, torch.tensor(list(kinds)))[:, None]
        others[t] = False
        hit = hit & others
        free += not bool(hit[:, cur + 1:].any())
    return free / len(scenarios) if scenarios else float("nan")
