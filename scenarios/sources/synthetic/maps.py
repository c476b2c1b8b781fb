"""Procedural road maps for the synthetic generator.

A map is a directed graph of *simulation lanes*: centerlines resampled at <= 1 m spacing, each with
a width, a speed limit, successors, same-direction neighbours (with an arc-length mapping so a lane
change can carry the position across) and, for intersection connectors, the turning movement and
the conflicts with other connectors. The families:

``straight``      multi-lane road (one- or two-way), optional parking strip with parked cars
``curved``        the same on an arc or an S-curve (radius >= 150 m)
``intersection``  4-way junction, major axis with priority, stop signs on the minor axis, optional
                  dedicated left-turn lanes
``t_junction``    3-way junction, the minor arm stops and yields
``merge``         one-way multi-lane road with an on-ramp feeding an acceleration lane that ends

All geometry is in the map frame (metres); :func:`build_map` rotates the whole map by a random angle
so headings are not axis-aligned. Lane tokens for the scenario are the simulation lanes split into
pieces of at most ``PIECE_LENGTH`` metres (:func:`lane_pieces`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import shapely
from rectify.geometry.frames import wrap_angle

MAP_FAMILIES: tuple[str, ...] = ("straight", "curved", "intersection", "t_junction", "merge")
PIECE_LENGTH = 30.0  # metres: longest lane token
TOKEN_SPACING = 2.0  # metres between points of an emitted lane token
LEFT, THROUGH, RIGHT = 0, 1, 2
LAT_ACCEL = 3.0  # m/s²: comfortable lateral acceleration that sets the speed through curves


@dataclass
class _Lane:
    pts: np.ndarray  # [n, 2] metres, <= 1 m spacing
    width: float
    speed: float
    in_inter: bool = False
    movement: int = -1  # connectors: LEFT / THROUGH / RIGHT
    major: bool = True
    stop_sign: bool = False  # must come to a stop at the end (minor approach)
    entry: bool = False  # starts at the map boundary: traffic spawns here
    exit: bool = False  # ends at the map boundary: traffic leaves here
    populate: bool = True  # initial traffic may be placed on it
    succ: list[int] = field(default_factory=list)
    left: tuple[int, float, float] | None = None  # (lane, ratio, shift): s_left = s * ratio + shift
    right: tuple[int, float, float] | None = None
    origin: int = -1  # connectors: the approach lane they leave from


@dataclass
class SimMap:
    """A finished map (arrays for the vectorised driver model).

    Attributes:
        family: map family name.
        lanes: the simulation lanes (python objects, used at build/emit time).
        pts: [sum n, 2] all lane points; lane ``l`` occupies ``start[l] : start[l] + count[l]``.
        heading: [sum n] tangent heading of each point (rad).
        start, count: [L] int64 index ranges into ``pts``.
        spacing: [L] metres between consecutive points of each lane.
        length: [L] metres.
        width, speed: [L] lane width (m) and speed limit (m/s).
        curve_speed: [L] m/s, the slowest comfortable speed along the lane (lateral accel bound).
        in_inter: [L] bool connector lanes.
        conflict: [L, L] bool connectors whose paths cross or merge (different origins).
        higher: [L, L] bool ``[c, d]``: connector ``d`` conflicts with ``c`` and has priority.
        sibling: [L, L] bool connectors leaving the same approach lane.
        parked: [K, 5] x, y, yaw, length, width of parked cars.
        stopped: list of (lane, s) where a broken-down vehicle stands in a travel lane.
        sidewalks: polylines (1 m spacing) beside straight and curved roads, for pedestrians.
        area: shapely geometry, the drivable area (union of lane corridors and junction boxes).
    """

    family: str
    lanes: list[_Lane]
    pts: np.ndarray
    heading: np.ndarray
    start: np.ndarray
    count: np.ndarray
    spacing: np.ndarray
    length: np.ndarray
    width: np.ndarray
    speed: np.ndarray
    curve_speed: np.ndarray
    in_inter: np.ndarray
    conflict: np.ndarray
    higher: np.ndarray
    sibling: np.ndarray
    parked: np.ndarray
    stopped: list[tuple[int, float]]
    area: object
    sidewalks: list = field(default_factory=list)  # [n, 2] polylines pedestrians walk along
    tokens: tuple | None = None  # cache of lane_pieces over all lanes


# ---------------------------------------------------------------------------------- geometry
def resample(pts: np.ndarray, step: float = 1.0) -> np.ndarray:
    """Resample a polyline at equal arc-length spacing of at most ``step`` metres."""
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(2, int(np.ceil(cum[-1] / step)) + 1)
    s = np.linspace(0.0, cum[-1], n)
    return np.stack([np.interp(s, cum, pts[:, 0]), np.interp(s, cum, pts[:, 1])], axis=1)


def _normals(pts: np.ndarray) -> np.ndarray:
    """Left unit normals of a polyline (central differences)."""
    t = np.gradient(pts, axis=0)
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    return np.stack([-t[:, 1], t[:, 0]], axis=1)


def offset(pts: np.ndarray, d: float) -> np.ndarray:
    """The polyline shifted ``d`` metres to its left (negative: right)."""
    return pts + d * _normals(pts)


def bezier(p0, h0, p3, h3, ctrl: float, n: int = 60) -> np.ndarray:
    """Cubic Bezier from ``p0`` heading ``h0`` to ``p3`` heading ``h3``, control arms ``ctrl`` m."""
    p0, p3 = np.asarray(p0, float), np.asarray(p3, float)
    p1 = p0 + ctrl * np.array([np.cos(h0), np.sin(h0)])
    p2 = p3 - ctrl * np.array([np.cos(h3), np.sin(h3)])
    t = np.linspace(0.0, 1.0, n)[:, None]
    return ((1 - t) ** 3) * p0 + 3 * ((1 - t) ** 2) * t * p1 + 3 * (1 - t) * t * t * p2 + t ** 3 * p3


def arc(radius: float, length: float, sign: float, start=(0.0, 0.0), heading: float = 0.0) -> np.ndarray:
    """A circular arc (``sign`` +1 turns left) of ``length`` metres, sampled every metre."""
    s = np.linspace(0.0, length, max(2, int(np.ceil(length)) + 1))
    ang = s / radius
    local = np.stack([radius * np.sin(ang), sign * radius * (1 - np.cos(ang))], axis=1)
    c, si = np.cos(heading), np.sin(heading)
    return np.asarray(start) + local @ np.array([[c, si], [-si, c]])


# ---------------------------------------------------------------------------------- builder
class _Builder:
    def __init__(self, rng: np.random.Generator, cfg) -> None:
        self.rng = rng
        self.cfg = cfg
        self.lanes: list[_Lane] = []
        self.extra_area: list = []
        self.parked: list[tuple[float, float, float, float, float]] = []
        self.stopped: list[tuple[int, float]] = []
        self.sidewalks: list[np.ndarray] = []

    def add(self, lane: _Lane) -> int:
        lane.pts = resample(lane.pts, 1.0)
        self.lanes.append(lane)
        return len(self.lanes) - 1

    def road(self, ref: np.ndarray, n_fwd: int, n_bwd: int, width: float, speed: float, *,
             fwd_entry=True, fwd_exit=True, bwd_entry=True, bwd_exit=True, major=True,
             ) -> tuple[list[int], list[int]]:
        """Lanes of a road along ``ref``: ``n_fwd`` along it (right of ref), ``n_bwd`` against it.

        Returns the lane ids of each direction, leftmost first.
        """
        ref = resample(ref, 1.0)
        fwd = [self.add(_Lane(offset(ref, -(k + 0.5) * width), width, speed, entry=fwd_entry,
                              exit=fwd_exit, major=major)) for k in range(n_fwd)]
        bwd = [self.add(_Lane(offset(ref, (k + 0.5) * width)[::-1].copy(), width, speed, entry=bwd_entry,
                              exit=bwd_exit, major=major)) for k in range(n_bwd)]
        for group in (fwd, bwd):
            for a, b in zip(group[:-1], group[1:]):  # a is left of b
                la, lb = self.length(a), self.length(b)
                self.lanes[a].right = (b, lb / la, 0.0)
                self.lanes[b].left = (a, la / lb, 0.0)
        return fwd, bwd

    def length(self, lane: int) -> float:
        return float(np.linalg.norm(np.diff(self.lanes[lane].pts, axis=0), axis=1).sum())

    def parking(self, ref: np.ndarray, lateral: float, side_heading_flip: bool) -> None:
        """A 2.4 m parking strip ``lateral`` m left of ``ref`` with parked cars along it."""
        ref = resample(ref, 1.0)
        strip = offset(ref, lateral)
        self.extra_area.append(shapely.buffer(shapely.linestrings(strip), 1.25, cap_style="flat"))
        total = len(strip) - 1
        s = float(self.rng.uniform(5.0, 25.0))
        heads = np.arctan2(np.gradient(strip[:, 1]), np.gradient(strip[:, 0]))
        while s < total - 6.0:
            length = float(self.rng.uniform(4.0, 5.2))
            if self.rng.random() < 0.55 * self.cfg.parked_density:
                i = int(s + length / 2)
                yaw = heads[i] + (np.pi if side_heading_flip else 0.0)
                self.parked.append((strip[i, 0], strip[i, 1], float(yaw), length, float(self.rng.uniform(1.75, 1.95))))
            s += length + float(self.rng.uniform(1.0, 3.0))


def _straight_like(b: _Builder, family: str) -> None:
    rng, cfg = b.rng, b.cfg
    width = float(rng.uniform(3.2, 3.8))
    speed = float(rng.uniform(11.0, 19.0))
    n_fwd = int(rng.choice([1, 2, 2, 3]))
    n_bwd = int(rng.choice([0, 1, 2, 2])) if n_fwd > 1 else int(rng.choice([1, 2]))
    length = float(rng.uniform(260.0, 340.0))
    if family == "straight":
        ref = np.stack([np.linspace(-length / 2, length / 2, int(length) + 1), np.zeros(int(length) + 1)], 1)
    else:
        radius = float(rng.uniform(300.0, 800.0))
        sign = float(rng.choice([-1.0, 1.0]))
        start = (-length / 2, 0.0)
        if rng.random() < 0.5:
            ref = arc(radius, length, sign, start)
        else:  # S-curve: two arcs of opposite sense
            first = arc(radius, length / 2, sign, start)
            h = np.arctan2(*(first[-1] - first[-2])[::-1])
            ref = np.concatenate([first, arc(radius, length / 2, -sign, first[-1], h)[1:]])
    fwd, bwd = b.road(ref, n_fwd, n_bwd, width, speed)
    # Parking strips on straight roads only (kerbside parking on a fast curve is rare).
    p_park = cfg.parking_prob if family == "straight" else 0.0
    if rng.random() < p_park:
        b.parking(ref, -(n_fwd * width + 1.25), False)
    if n_bwd and rng.random() < p_park:
        b.parking(ref, n_bwd * width + 1.25, True)
    # Sidewalks beyond the kerb (and beyond any parking strip) for pedestrians.
    b.sidewalks += [resample(offset(ref, -(n_fwd * width + 3.8)), 1.0), resample(offset(ref, n_bwd * width + 3.8), 1.0)]
    # A broken-down vehicle in a travel lane forces lane changes (or a queue on a 1-lane road).
    if rng.random() < cfg.stopped_prob:
        group = fwd if (len(fwd) > 1 or not bwd) else bwd
        lane = int(rng.choice(group))
        b.stopped.append((lane, float(rng.uniform(0.45, 0.8)) * b.length(lane)))


def _junction(b: _Builder, three_way: bool) -> None:
    rng = b.rng
    width = float(rng.uniform(3.2, 3.7))
    major_speed = float(rng.uniform(11.0, 16.0))
    minor_speed = float(rng.uniform(8.0, 12.0))
    arm_len = float(rng.uniform(110.0, 140.0))
    arms = [0, 1, 2, 3] if not three_way else [0, 2, int(rng.choice([1, 3]))]
    angles = {k: k * np.pi / 2 + float(rng.uniform(-0.12, 0.12)) for k in arms}
    spec = {}
    for k in arms:
        major = k in (0, 2)
        n_through = int(rng.choice([1, 2])) if major else 1
        turn_lane = bool(rng.random() < (0.6 if major else 0.3))
        spec[k] = (major, n_through, turn_lane)
    # Minor approaches either stop (all-stop sign) or only yield (give way, no mandatory stop).
    stop_control = bool(rng.random() < b.cfg.stop_sign_prob)
    half = max((n + int(t)) * width for (_, n, t) in spec.values()) + 1.0
    r0 = half + 3.0
    inbound: dict[int, list[int]] = {}
    outbound: dict[int, list[int]] = {}
    for k in arms:
        major, n_through, turn_lane = spec[k]
        u = np.array([np.cos(angles[k]), np.sin(angles[k])])
        t = np.linspace(arm_len, r0, int(arm_len - r0) + 1)[:, None]
        ref = t * u  # outer -> inner
        n_in = n_through + int(turn_lane)
        n_out = max(1, n_through)
        fin, fout = b.road(ref, n_in, n_out, width, major_speed if major else minor_speed,
                           fwd_entry=True, fwd_exit=False, bwd_entry=False, bwd_exit=True, major=major)
        for lane in fin:
            b.lanes[lane].stop_sign = (not major) and stop_control
        inbound[k], outbound[k] = fin, fout
    # Movements allowed from each inbound lane (leftmost first).
    con_ids: list[int] = []
    for k in arms:
        major, n_through, turn_lane = spec[k]
        fin = inbound[k]
        h_in = angles[k] + np.pi
        targets = {}
        for m in arms:
            if m == k:
                continue
            delta = wrap_angle(angles[m] - h_in)
            mv = THROUGH if abs(delta) < np.pi / 4 else (LEFT if delta > 0 else RIGHT)
            targets[mv] = m
        allowed: list[set[int]] = [set() for _ in fin]
        through_lanes = fin[int(turn_lane):]
        if turn_lane:
            allowed[0].add(LEFT)
        else:
            allowed[0].add(LEFT)
        for j, _ in enumerate(through_lanes):
            allowed[j + int(turn_lane)].add(THROUGH)
        allowed[-1].add(RIGHT)
        if THROUGH not in targets:  # minor arm of a T: left from the leftmost, right from the rightmost
            allowed = [{mv for mv in a if mv != THROUGH} for a in allowed]
            if not allowed[0]:
                allowed[0].add(LEFT)
        for j, lane in enumerate(fin):
            for mv in sorted(allowed[j]):
                if mv not in targets:
                    continue
                m = targets[mv]
                outs = outbound[m]
                if mv == LEFT:
                    dst = outs[0]
                elif mv == RIGHT:
                    dst = outs[-1]
                else:
                    dst = outs[min(j - int(turn_lane), len(outs) - 1)]
                p0, p3 = b.lanes[lane].pts[-1], b.lanes[dst].pts[0]
                h0 = float(np.arctan2(*(b.lanes[lane].pts[-1] - b.lanes[lane].pts[-2])[::-1]))
                h3 = float(np.arctan2(*(b.lanes[dst].pts[1] - b.lanes[dst].pts[0])[::-1]))
                chord = float(np.linalg.norm(p3 - p0))
                pts = bezier(p0, h0, p3, h3, 0.42 * chord if mv != THROUGH else chord / 3)
                c = b.add(_Lane(pts, width, min(b.lanes[lane].speed, b.lanes[dst].speed), in_inter=True,
                                movement=mv, major=b.lanes[lane].major, populate=False, origin=lane))
                b.lanes[lane].succ.append(c)
                b.lanes[c].succ.append(dst)
                con_ids.append(c)
    # The junction box fills the gaps between connector corridors.
    if con_ids:
        allp = np.concatenate([b.lanes[c].pts for c in con_ids])
        b.extra_area.append(shapely.convex_hull(shapely.multipoints(allp)).buffer(0.5))


def _merge(b: _Builder) -> None:
    rng = b.rng
    width = float(rng.uniform(3.4, 3.8))
    speed = float(rng.uniform(16.0, 25.0))
    n = int(rng.choice([2, 2, 3]))
    length = float(rng.uniform(340.0, 420.0))
    x0 = -length / 2
    ref = np.stack([np.linspace(x0, -x0, int(length) + 1), np.zeros(int(length) + 1)], 1)
    fwd, _ = b.road(ref, n, 0, width, speed)
    acc_start = float(rng.uniform(0.35, 0.45)) * length
    acc_len = float(rng.uniform(90.0, 140.0))
    y = -(n + 0.5) * width
    acc_pts = np.stack([np.linspace(x0 + acc_start, x0 + acc_start + acc_len, int(acc_len) + 1),
                        np.full(int(acc_len) + 1, y)], 1)
    acc = b.add(_Lane(acc_pts, width, speed, entry=False, exit=False, populate=False))
    main = fwd[-1]
    b.lanes[acc].left = (main, 1.0, acc_start)
    ramp_len = 80.0
    ang = float(rng.uniform(0.12, 0.22))
    p0 = np.array([x0 + acc_start - ramp_len * np.cos(ang), y - ramp_len * np.sin(ang)])
    ramp = bezier(p0, ang, acc_pts[0], 0.0, ramp_len / 3)
    r = b.add(_Lane(ramp, width, speed * 0.8, entry=True, exit=False))
    b.lanes[r].succ.append(acc)


def build_map(family: str, rng: np.random.Generator, cfg) -> SimMap:
    """Build one map of ``family`` with random parameters drawn from ``rng``."""
    if family not in MAP_FAMILIES:
        raise ValueError(f"unknown map family {family!r}; expected one of {MAP_FAMILIES}")
    b = _Builder(rng, cfg)
    if family in ("straight", "curved"):
        _straight_like(b, family)
    elif family == "intersection":
        _junction(b, three_way=False)
    elif family == "t_junction":
        _junction(b, three_way=True)
    else:
        _merge(b)
    return _finish(b, family, float(rng.uniform(-np.pi, np.pi)))


def _finish(b: _Builder, family: str, rotation: float) -> SimMap:
    c, s = np.cos(rotation), np.sin(rotation)
    rot = np.array([[c, s], [-s, c]])  # row vectors: p @ rot rotates by +rotation
    lanes = b.lanes
    for lane in lanes:
        lane.pts = lane.pts @ rot
    n_l = len(lanes)
    count = np.array([len(la.pts) for la in lanes], dtype=np.int64)
    start = np.concatenate([[0], np.cumsum(count)[:-1]]).astype(np.int64)
    pts = np.concatenate([la.pts for la in lanes])
    heading = np.concatenate([_headings(la.pts) for la in lanes])
    length = np.array([np.linalg.norm(np.diff(la.pts, axis=0), axis=1).sum() for la in lanes])
    spacing = length / (count - 1)
    width = np.array([la.width for la in lanes])
    speed = np.array([la.speed for la in lanes])
    curve_speed = np.empty(n_l)
    for i, la in enumerate(lanes):
        h = _headings(la.pts)
        dh = np.abs(wrap_angle(np.diff(h))) / spacing[i]
        kappa = float(np.convolve(dh, np.ones(3) / 3, mode="same").max()) if len(dh) else 0.0
        curve_speed[i] = min(la.speed, np.sqrt(LAT_ACCEL / max(kappa, 1e-6)))
    in_inter = np.array([la.in_inter for la in lanes], dtype=bool)
    conflict = np.zeros((n_l, n_l), dtype=bool)
    higher = np.zeros((n_l, n_l), dtype=bool)
    sibling = np.zeros((n_l, n_l), dtype=bool)
    cons = np.nonzero(in_inter)[0]
    for ii, a in enumerate(cons):
        for bb in cons[ii + 1:]:
            la, lb = lanes[a], lanes[bb]
            if la.origin == lb.origin:
                sibling[a, bb] = sibling[bb, a] = True
                continue
            d = np.linalg.norm(la.pts[:, None, :] - lb.pts[None, :, :], axis=-1).min()
            if d < 2.8:
                conflict[a, bb] = conflict[bb, a] = True
                pa = 10 * la.major + (3, 4, 2)[la.movement]
                pb = 10 * lb.major + (3, 4, 2)[lb.movement]
                if (pa, -a) > (pb, -bb):
                    higher[bb, a] = True
                else:
                    higher[a, bb] = True
    parked = np.array(b.parked, dtype=float).reshape(-1, 5)
    if len(parked):
        parked[:, :2] = parked[:, :2] @ rot
        parked[:, 2] += rotation
    lines = [shapely.simplify(shapely.linestrings(la.pts), 0.02) for la in lanes]
    corridors = shapely.buffer(np.array(lines, dtype=object), width / 2 + 0.08, cap_style="square")
    extra = [_rotate_geom(g, rotation) for g in b.extra_area]
    area = shapely.union_all(list(corridors) + extra)
    return SimMap(family, lanes, pts, heading, start, count, spacing, length, width, speed, curve_speed,
                  in_inter, conflict, higher, sibling, parked, b.stopped, area,
                  sidewalks=[w @ rot for w in b.sidewalks])


def _headings(p: np.ndarray) -> np.ndarray:
    g = np.gradient(p, axis=0)
    return np.arctan2(g[:, 1], g[:, 0])


def _rotate_geom(g, rotation: float):
    """``g`` rotated by ``rotation`` radians about the origin."""
    c, s = np.cos(rotation), np.sin(rotation)
    return shapely.transform(g, lambda p: p @ np.array([[c, s], [-s, c]]))


# ---------------------------------------------------------------------------------- emission
def lane_pieces(m: SimMap, keep: np.ndarray | None = None):
    """Split the simulation lanes into tokens of at most ``PIECE_LENGTH`` metres.

    Args:
        m: the map.
        keep: optional [L] bool — lanes to emit (others are dropped with their edges).

    Returns:
        ``(points [K, P, 2], mask [K, P], in_intersection [K], speed [K], successors [K, K],
        neighbours [K, K])`` in the map frame, tokens sampled every ``TOKEN_SPACING`` metres.
    """
    if m.tokens is None:  # computed once per map, subset per scenario
        m.tokens = _all_pieces(m)
    pts, mask, inter, speed, succ, neigh, owner = m.tokens
    if keep is None:
        return pts, mask, inter, speed, succ, neigh
    sel = np.nonzero(keep[owner])[0]
    p_max = int(mask[sel].sum(1).max()) if len(sel) else 2
    return (pts[sel, :p_max], mask[sel, :p_max], inter[sel], speed[sel], succ[np.ix_(sel, sel)],
            neigh[np.ix_(sel, sel)])


def _all_pieces(m: SimMap):
    n_l = len(m.lanes)
    keep = np.ones(n_l, dtype=bool)
    pieces: list[np.ndarray] = []
    ranges: dict[int, list[tuple[int, float, float]]] = {}  # lane -> [(token, s0, s1)]
    for lane in np.nonzero(keep)[0]:
        n_p = max(1, int(np.ceil(m.length[lane] / PIECE_LENGTH - 1e-6)))
        lp = m.pts[m.start[lane]: m.start[lane] + m.count[lane]]
        cuts = np.linspace(0, len(lp) - 1, n_p + 1)
        ranges[lane] = []
        for k in range(n_p):
            a, bnd = int(round(cuts[k])), int(round(cuts[k + 1]))
            step = max(1, int(round(TOKEN_SPACING / m.spacing[lane])))
            idx = np.arange(a, bnd + 1, step)
            if idx[-1] != bnd:
                idx = np.append(idx, bnd)
            ranges[lane].append((len(pieces), a * m.spacing[lane], bnd * m.spacing[lane]))
            pieces.append(lp[idx])
    k_n = len(pieces)
    p_max = max(len(p) for p in pieces)
    pts = np.zeros((k_n, p_max, 2))
    mask = np.zeros((k_n, p_max), dtype=bool)
    for i, p in enumerate(pieces):
        pts[i, : len(p)] = p
        mask[i, : len(p)] = True
    inter = np.zeros(k_n, dtype=bool)
    speed = np.zeros(k_n)
    succ = np.zeros((k_n, k_n), dtype=bool)
    neigh = np.zeros((k_n, k_n), dtype=bool)
    for lane, rs in ranges.items():
        la = m.lanes[lane]
        for tok, _, _ in rs:
            inter[tok] = la.in_inter
            speed[tok] = la.speed
        for (t0, _, _), (t1, _, _) in zip(rs[:-1], rs[1:]):
            succ[t0, t1] = True
        for nxt in la.succ:
            if nxt in ranges:
                succ[rs[-1][0], ranges[nxt][0][0]] = True
        for side in (la.left, la.right):
            if side is None or side[0] not in ranges:
                continue
            other, ratio, shift = side
            for tok, s0, s1 in rs:
                a0, a1 = s0 * ratio + shift, s1 * ratio + shift
                for tok2, u0, u1 in ranges[other]:
                    if min(a1, u1) - max(a0, u0) > 1.0:
                        neigh[tok, tok2] = neigh[tok2, tok] = True
    owner = np.zeros(k_n, dtype=np.int64)
    for lane, rs in ranges.items():
        for tok, _, _ in rs:
            owner[tok] = lane
    return pts, mask, inter, speed, succ, neigh, owner
