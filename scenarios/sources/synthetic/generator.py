"""Synthetic scenarios: a procedural map, rule-based traffic, a chosen target, packed as a Scenario.

``generate_scenario(config, index)`` is a pure function of ``(config.seed, index)``: it draws a map
family and its parameters, simulates traffic at 10 Hz (:mod:`.traffic`), logs it at ``config.dt``
and picks a target vehicle that is valid over the whole window, interacts with someone (another
agent within ``INTERACTION_RADIUS`` m during the future) and — with the probabilities of
``config.manoeuvre_weights`` — performs a turn, a lane change or a stop/strong braking.

Scenarios come in groups of ``GROUP_SIZE`` consecutive indices that share one simulated scene
(two logged windows ``WINDOW_SHIFT_S`` apart, distinct targets within a window), which amortises
the map and the simulation; split index ranges must start on group boundaries.

Guarantees (tested on >= 500 scenarios): no two valid boxes overlap at any logged step (the rare
colliding agent the driver model leaves — about 1 in 100 scenarios, at junctions — is dropped
from the log, never the target), vehicle centres stay on the drivable area (polygons and raster),
|acceleration| <= 8 m/s², vehicle yaw rate <= 1.5 rad/s.

Logged headings are the motion direction of the logged ``dt``-spaced positions, by the simulator's
rule (:mod:`rectify.geometry.kinematics`), not the driver model's instantaneous 10 Hz tangent (they
differ by up to ~0.12 rad in lane changes and turn entries): log replay then reproduces them —
exactly where ``future_s`` equals the simulated ``h_pred`` (the default 6 s), because at the
horizon's last step the simulator takes the one-sided form, as the rule does at the log's end.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
import shapely
import torch
from rectify.errors import ConfigError
from rectify.geometry.frames import wrap_angle
from rectify.geometry.kinematics import track_headings
from rectify.geometry.raster import DEFAULT_RESOLUTION, pack_bits, raster_window
from rectify.horizons import steps_in
from rectify.processes import spawn_context
from rectify.scenarios.schema import AgentKind, Scenario, ScenarioMeta
from rectify.scenarios.sources.synthetic.maps import (
    LEFT,
    MAP_FAMILIES,
    RIGHT,
    build_map,
    lane_pieces,
)
from rectify.scenarios.sources.synthetic.traffic import SIM_DT, pedestrians, simulate
from tqdm import tqdm

INTERACTION_RADIUS = 15.0  # m: some agent must come this close to the target in the future
MANOEUVRES: tuple[str, ...] = ("turn", "lane_change", "stop", "any")


#: The range each numeric knob of :class:`SyntheticConfig` may take: ``(low, high, low_open)``. The
#: upper bounds keep one scenario's allocations small (the raster is at most
#: ``(2 * raster_margin + track extent) / raster_resolution`` cells a side) and the traffic
#: simulation's agent count bounded; they lie far beyond any setting the generator was tuned for.
LIMITS: dict[str, tuple[float, float, bool]] = {
    "dt": (0.0, 10.0, True),
    "history_s": (0.0, 60.0, True),
    "future_s": (0.0, 60.0, True),
    "density": (0.0, 10.0, True),
    "speed_spread": (0.0, 10.0, True),
    "stop_sign_prob": (0.0, 1.0, False),
    "parking_prob": (0.0, 1.0, False),
    "parked_density": (0.0, 10.0, False),
    "stopped_prob": (0.0, 1.0, False),
    "pedestrian_density": (0.0, 100.0, False),
    "warmup_s": (0.0, 600.0, False),
    "raster_margin": (0.0, 500.0, False),
    "raster_resolution": (0.1, 10.0, False),
    "agent_radius": (0.0, 1000.0, True),
}


@dataclass(frozen=True)
class SyntheticConfig:
    """Knobs of the synthetic generator (difficulty and sampling).

    Attributes:
        seed: base seed; scenario ``i`` uses ``np.random.default_rng([seed, i])``.
        dt: logged time step (s), a multiple of the 0.1 s simulation step.
        history_s: seconds of logged history before and including ``current`` (the observation).
        future_s: seconds of logged future after ``current`` (the labels and the replayed agents).
        density: traffic density multiplier (initial spacing and inflow).
        speed_spread: spread of desired speeds around the limit (1 = default sigma 12%).
        family_weights: sampling weight of each map family, in the order of ``MAP_FAMILIES``.
        manoeuvre_weights: probability of asking for a target that turns, changes lanes,
            stops/brakes hard, or anything, in the order of ``MANOEUVRES`` (falls back to any).
        stop_sign_prob: probability that a junction's minor approaches have stop signs (else
            they only yield).
        parking_prob: probability of a parking strip along each road side (straight roads).
        parked_density: fill factor of parking strips.
        stopped_prob: probability of a broken-down vehicle in a travel lane (straight/curved).
        pedestrian_density: pedestrians per 100 m of sidewalk (straight/curved roads; 0 = none).
        warmup_s: simulated seconds before the logged window (lets traffic settle).
        raster_margin: metres of raster around the target's track bounding box.
        raster_resolution: metres per raster cell.
        agent_radius: agents never closer than this to the target (m) are left out.
    """

    seed: int = 0
    dt: float = 0.5
    history_s: float = 2.0
    future_s: float = 6.0
    density: float = 0.8
    speed_spread: float = 1.0
    family_weights: tuple[float, ...] = (0.2, 0.1, 0.3, 0.22, 0.18)
    manoeuvre_weights: tuple[float, ...] = (0.6, 0.28, 0.05, 0.07)
    stop_sign_prob: float = 0.5
    parking_prob: float = 0.5
    parked_density: float = 1.0
    stopped_prob: float = 0.35
    pedestrian_density: float = 2.0
    warmup_s: float = 3.0
    raster_margin: float = 50.0
    raster_resolution: float = DEFAULT_RESOLUTION
    agent_radius: float = 80.0

    def __post_init__(self) -> None:
        """Refuse a value outside :data:`LIMITS` (finite numbers only) before anything is generated:
        :class:`~rectify.errors.ConfigError` naming the field, the value and the allowed range."""
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or not 0 <= self.seed < 2**63:
            raise ConfigError(f"SyntheticConfig.seed must be an int in [0, 2**63), got {self.seed!r}")
        for name, (low, high, low_open) in LIMITS.items():
            value = getattr(self, name)
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if not ok or not ((value > low) if low_open else (value >= low)) or value > high:
                allowed = f"{'(' if low_open else '['}{low:g}, {high:g}]"
                raise ConfigError(f"SyntheticConfig.{name} must be a finite number in {allowed}, got {value!r}")
        if abs(self.dt / SIM_DT - round(self.dt / SIM_DT)) > 1e-6:
            raise ConfigError(f"SyntheticConfig.dt must be a positive multiple of {SIM_DT} s, got {self.dt}")
        for name in ("history_s", "future_s"):
            try:
                steps_in(getattr(self, name), self.dt, name=f"SyntheticConfig.{name}")
            except ValueError as e:
                raise ConfigError(str(e)) from None
        for name, n in (("family_weights", len(MAP_FAMILIES)), ("manoeuvre_weights", len(MANOEUVRES))):
            w = tuple(getattr(self, name))
            if (len(w) != n or any(not isinstance(x, (int, float)) or not math.isfinite(x) or x < 0 for x in w)
                    or sum(w) <= 0):
                raise ConfigError(f"SyntheticConfig.{name} needs {n} finite non-negative weights with a positive "
                                  f"sum, got {w}")
            object.__setattr__(self, name, tuple(float(x) for x in w))

    @property
    def current(self) -> int:
        return steps_in(self.history_s, self.dt)

    @property
    def num_steps(self) -> int:
        return self.current + steps_in(self.future_s, self.dt) + 1


# ---------------------------------------------------------------------------------- boxes
def box_overlap(xy_a, yaw_a, size_a, xy_b, yaw_b, size_b, margin: float = 0.0) -> np.ndarray:
    """Strict overlap of oriented boxes (separating-axis test), broadcasting over leading dims.

    ``xy [..., 2]``, ``yaw [...]``, ``size [..., 2]`` (length, width). ``margin`` inflates the
    boxes (metres on each side). Returns bool ``[...]``.
    """
    ua = np.stack([np.cos(yaw_a), np.sin(yaw_a)], -1)
    ub = np.stack([np.cos(yaw_b), np.sin(yaw_b)], -1)
    va = np.stack([-ua[..., 1], ua[..., 0]], -1)
    vb = np.stack([-ub[..., 1], ub[..., 0]], -1)
    la, wa = size_a[..., 0] / 2 + margin, size_a[..., 1] / 2 + margin
    lb, wb = size_b[..., 0] / 2 + margin, size_b[..., 1] / 2 + margin
    d = xy_b - xy_a
    sep = np.zeros(np.broadcast(la, lb, d[..., 0]).shape, dtype=bool)
    for axis in (ua, va, ub, vb):
        ra = la * np.abs((ua * axis).sum(-1)) + wa * np.abs((va * axis).sum(-1))
        rb = lb * np.abs((ub * axis).sum(-1)) + wb * np.abs((vb * axis).sum(-1))
        sep |= np.abs((d * axis).sum(-1)) >= ra + rb
    return ~sep


def _collisions(xy, yaw, size, valid, margin: float) -> np.ndarray:
    """Pairs ``[P, 2]`` of agents whose boxes overlap at some step (``xy [A, T, 2]``)."""
    a = xy.shape[0]
    i, j = np.triu_indices(a, 1)
    reach = np.hypot(size[:, 0], size[:, 1]) / 2 + margin
    near = np.linalg.norm(xy[i] - xy[j], axis=-1) < (reach[i] + reach[j])[:, None]
    near &= valid[i] & valid[j]
    cand = np.nonzero(near.any(-1))[0]
    if not len(cand):
        return np.zeros((0, 2), dtype=np.int64)
    ci, cj = i[cand], j[cand]
    hit = box_overlap(xy[ci], yaw[ci], size[ci][:, None], xy[cj], yaw[cj], size[cj][:, None], margin)
    hit &= near[cand]
    k = hit.any(-1)
    return np.stack([ci[k], cj[k]], 1)


# ---------------------------------------------------------------------------------- raster
def fill_rings(rings: list[np.ndarray], origin: tuple[float, float], resolution: float,
               shape: tuple[int, int]) -> np.ndarray:
    """Even-odd scanline fill: cells ``[H, W]`` whose centre lies inside the rings (closed).

    Equivalent to ``shapely.contains_xy`` on a polygon with these rings (up to points exactly on
    an edge), but vectorised over edges — far faster than a per-cell test.
    """
    h, w = shape
    if not rings:
        return np.zeros(shape, dtype=bool)
    p0 = np.concatenate([r for r in rings])
    p1 = np.concatenate([np.roll(r, -1, axis=0) for r in rings])
    ox, oy = origin
    y0, y1 = p0[:, 1], p1[:, 1]
    ymin, ymax = np.minimum(y0, y1), np.maximum(y0, y1)
    r_lo = np.clip(np.ceil((ymin - oy) / resolution - 0.5), 0, h).astype(np.int64)
    r_hi = np.clip(np.ceil((ymax - oy) / resolution - 0.5), 0, h).astype(np.int64)
    cnt = r_hi - r_lo
    keep = cnt > 0
    e = np.repeat(np.nonzero(keep)[0], cnt[keep])
    if not len(e):
        return np.zeros(shape, dtype=bool)
    first = np.repeat(np.cumsum(cnt[keep]) - cnt[keep], cnt[keep])
    rows = r_lo[e] + (np.arange(len(e)) - first)
    yc = oy + (rows + 0.5) * resolution
    t = (yc - y0[e]) / (y1[e] - y0[e])
    xc = p0[e, 0] + t * (p1[e, 0] - p0[e, 0])
    cols = np.clip(np.ceil((xc - ox) / resolution - 0.5), 0, w).astype(np.int64)
    # Column-major toggles so the running sum adds whole contiguous rows (fast); only the parity
    # matters, so a wrapping uint8 sum is exact.
    toggles = np.zeros((w + 1, h), dtype=np.uint8)
    np.add.at(toggles, (cols, rows), 1)
    return (np.cumsum(toggles[:w], axis=0, dtype=np.uint8) & 1).view(bool).T


def _rings(area) -> tuple[list[np.ndarray], list[bool]]:
    polys = list(area.geoms) if hasattr(area, "geoms") else [area]
    rings, holes = [], []
    for p in polys:
        if p.is_empty or p.geom_type != "Polygon":
            continue
        rings.append(np.asarray(p.exterior.coords)[:-1])
        holes.append(False)
        for hole in p.interiors:
            rings.append(np.asarray(hole.coords)[:-1])
            holes.append(True)
    return rings, holes


# ---------------------------------------------------------------------------------- target
def _target_classes(log, m, cfg):
    """Candidate targets of a logged window and which manoeuvres each performs."""
    cur, t_n = cfg.current, cfg.num_steps
    valid = log.valid
    is_vehicle = np.ones(valid.shape[1], bool) if log.kind is None else log.kind == int(AgentKind.VEHICLE)
    cand = np.nonzero(valid.all(0) & ~log.frozen & is_vehicle)[0]
    if not len(cand):
        return cand, {}
    fut = slice(cur + 1, t_n)
    d = np.linalg.norm(log.xy[fut][:, cand, None] - log.xy[fut][:, None], axis=-1)  # [Tf, K, C]
    d = np.where(valid[fut][:, None], d, np.inf)
    d[:, np.arange(len(cand)), cand] = np.inf
    cand = cand[(d < INTERACTION_RADIUS).any((0, 2))]
    if not len(cand):
        return cand, {}
    mv = log.lane[:, cand]
    movement = np.array([la.movement for la in m.lanes])
    on_turn = np.isin(movement[np.maximum(mv, 0)], (LEFT, RIGHT)) & (mv >= 0)
    dyaw = np.abs(wrap_angle(log.yaw[-1, cand] - log.yaw[0, cand]))
    sp = log.speed[:, cand]
    acc = np.diff(sp, axis=0) / cfg.dt
    return cand, {
        "turn": on_turn.any(0) & (dyaw > 0.6),
        "lane_change": log.lane_changes[:, cand].any(0),
        "stop": (sp.min(0) < 0.5) | (acc.min(0) < -3.0),
        "any": np.ones(len(cand), bool),
    }


def _choose_targets(log, m, cfg, indices) -> list[tuple[int, str] | None]:
    """Distinct targets for the scenario ``indices`` sharing one logged window (in order).

    Scenario ``i`` draws its requested manoeuvre and its pick with ``default_rng([seed, i, 1])``;
    ``None`` where no unused candidate is left.
    """
    cand, classes = _target_classes(log, m, cfg)
    used = np.zeros(len(cand), bool)
    w = np.array(cfg.manoeuvre_weights)
    out: list[tuple[int, str] | None] = []
    for index in indices:
        if not len(cand) or used.all():
            out.append(None)
            continue
        rng = np.random.default_rng([cfg.seed, index, 1])
        want = MANOEUVRES[int(rng.choice(len(MANOEUVRES), p=w / w.sum()))]
        pool = np.nonzero(classes[want] & ~used)[0]
        if not len(pool):
            want, pool = "any", np.nonzero(~used)[0]
        k = int(rng.choice(pool))
        used[k] = True
        out.append((int(cand[k]), want))
    return out


# ---------------------------------------------------------------------------------- scenario
# Scenarios come in groups of GROUP_SIZE that share one simulated scene (like the several target
# instances of one nuScenes scene): member k logs window k % NUM_WINDOWS, the windows starting
# WINDOW_SHIFT_S apart after the warm-up; targets are distinct within a window. This amortises the map and
# the traffic simulation. Splits must therefore be group-aligned (see prepare.py).
GROUP_SIZE = 8  # divides the default split sizes (512/128/128), so splits never share a scene
NUM_WINDOWS = 2
WINDOW_SHIFT_S = 4.0


def _family(cfg, rng) -> str:
    w = np.array(cfg.family_weights)
    return MAP_FAMILIES[int(rng.choice(len(MAP_FAMILIES), p=w / w.sum()))]


@functools.lru_cache(maxsize=2)
def _group(cfg: SyntheticConfig, group: int):
    """The shared scene of a group: map, log (both windows), and the members' targets."""
    rng = np.random.default_rng([cfg.seed, group, 0])
    shift = max(1, round(WINDOW_SHIFT_S / cfg.dt))  # about WINDOW_SHIFT_S, whatever dt
    m = build_map(_family(cfg, rng), rng, cfg)
    num = cfg.num_steps + (NUM_WINDOWS - 1) * shift
    log = _with_pedestrians(simulate(m, rng, cfg, warmup_s=cfg.warmup_s, dt=cfg.dt, num_steps=num),
                            m, cfg, [cfg.seed, group, 3], num)
    windows, targets = [], {}
    for w in range(NUM_WINDOWS):
        wlog = log.window(w * shift, cfg.num_steps)
        windows.append(wlog)
        members = [group * GROUP_SIZE + k for k in range(w, GROUP_SIZE, NUM_WINDOWS)]
        for index, choice in zip(members, _choose_targets(wlog, m, cfg, members)):
            targets[index] = (w, choice)
    return m, windows, targets


def _with_pedestrians(log, m, cfg, seed, num_steps):
    """Add sidewalk pedestrians (their own RNG stream, so traffic does not depend on them)."""
    if cfg.pedestrian_density <= 0 or not m.sidewalks:
        return log
    peds = pedestrians(m, np.random.default_rng(seed), cfg.pedestrian_density, start_s=cfg.warmup_s,
                       dt=cfg.dt, num_steps=num_steps)
    return log.with_agents(*peds, kind=int(AgentKind.PEDESTRIAN))


def _generate_arrays(cfg: SyntheticConfig, index: int) -> tuple[dict, ScenarioMeta, dict]:
    m, windows, targets = _group(cfg, index // GROUP_SIZE)
    w, choice = targets[index]
    if choice is not None:
        return _pack(cfg, index, m, windows[w], choice[0], choice[1])
    # Not enough distinct targets in the shared scene: a scene of this scenario's own.
    rng = np.random.default_rng([cfg.seed, index, 2])
    for _attempt in range(10):
        m = build_map(_family(cfg, rng), rng, cfg)
        log = _with_pedestrians(simulate(m, rng, cfg, warmup_s=cfg.warmup_s, dt=cfg.dt, num_steps=cfg.num_steps),
                                m, cfg, [cfg.seed, index, 3], cfg.num_steps)
        choice = _choose_targets(log, m, cfg, [index])[0]
        if choice is not None:
            return _pack(cfg, index, m, log, choice[0], choice[1])
    raise RuntimeError(f"synthetic scenario {cfg.seed}-{index}: no suitable target in 10 attempts")


def _pack(cfg, index, m, log, target, wanted):
    t_n, cur = cfg.num_steps, cfg.current
    # Agents [A, T]: simulated vehicles and pedestrians ever valid, then parked cars (static VEHICLEs).
    used = np.nonzero(log.valid.any(0))[0]
    used = np.concatenate([[target], used[used != target]])
    xy = log.xy[:, used].transpose(1, 0, 2)
    yaw = log.yaw[:, used].T
    speed = log.speed[:, used].T
    valid = log.valid[:, used].T
    size = log.size[used]
    kind = (np.zeros(len(used), np.int64) if log.kind is None else log.kind[used]).astype(np.int64)
    if len(m.parked):
        k = len(m.parked)
        xy = np.concatenate([xy, np.repeat(m.parked[:, None, :2], t_n, 1)])
        yaw = np.concatenate([yaw, np.repeat(m.parked[:, None, 2], t_n, 1)])
        speed = np.concatenate([speed, np.zeros((k, t_n))])
        valid = np.concatenate([valid, np.ones((k, t_n), bool)])
        size = np.concatenate([size, m.parked[:, 3:5]])
        kind = np.concatenate([kind, np.full(k, int(AgentKind.VEHICLE), np.int64)])
    # Keep agents that come near the target.
    dist = np.linalg.norm(xy - xy[:1], axis=-1)
    keep = (np.where(valid, dist, np.inf) < cfg.agent_radius).any(1)
    keep[0] = True
    xy, yaw, speed, valid, size, kind = xy[keep], yaw[keep], speed[keep], valid[keep], size[keep], kind[keep]
    # Log the headings the simulator infers from these dt-spaced positions (float32, target-local as
    # stored), not the driver model's 10 Hz tangent, so that log replay reproduces them.
    local = (xy - xy[0, cur]).astype(np.float32).astype(np.float64)
    yaw = track_headings(torch.from_numpy(local), torch.from_numpy(valid), torch.from_numpy(yaw), cfg.dt).numpy()
    # Drop agents the driver model let collide (never the target): the log stays collision-free.
    dropped = 0
    for _ in range(8):
        pairs = _collisions(xy, yaw, size, valid, margin=0.02)
        if not len(pairs):
            break
        bad = np.unique(np.where(pairs[:, 0] == 0, pairs[:, 1], np.maximum(pairs[:, 0], pairs[:, 1])))
        ok = np.ones(len(xy), bool)
        ok[bad] = False
        dropped += int((~ok).sum())
        xy, yaw, speed, valid, size, kind = xy[ok], yaw[ok], speed[ok], valid[ok], size[ok], kind[ok]
    origin = xy[0, cur].copy()
    xy = xy - origin
    vel = speed[..., None] * np.stack([np.cos(yaw), np.sin(yaw)], -1)
    xy = np.where(valid[..., None], xy, 0.0)
    vel = np.where(valid[..., None], vel, 0.0)
    yaw = np.where(valid, yaw, 0.0)
    # Map: lane tokens near the target, drivable polygons, raster around the target's track.
    track = xy[0]
    lo, hi = track.min(0), track.max(0)
    pts_in = ((m.pts - origin >= lo - 100.0) & (m.pts - origin <= hi + 100.0)).all(1)
    near = np.add.reduceat(pts_in.astype(np.int64), m.start) > 0
    lanes, lanes_mask, inter, lspeed, succ, neigh = lane_pieces(m, near)
    lanes = np.where(lanes_mask[..., None], lanes - origin, 0.0)
    area = shapely.transform(m.area, lambda p: p - origin)
    area_s = shapely.simplify(area, 0.05)
    rings, holes = _rings(area_s)
    v_max = max(len(r) for r in rings)
    polys = np.zeros((len(rings), v_max, 2))
    pmask = np.zeros((len(rings), v_max), bool)
    for g, r in enumerate(rings):
        polys[g, : len(r)] = r
        pmask[g, : len(r)] = True
    bounds = (lo[0] - cfg.raster_margin, lo[1] - cfg.raster_margin, hi[0] + cfg.raster_margin,
              hi[1] + cfg.raster_margin)
    r_origin, r_shape = raster_window(bounds, cfg.raster_resolution)
    cells = fill_rings(rings, r_origin, cfg.raster_resolution, r_shape)
    arrays = dict(
        xy=xy.astype(np.float32), yaw=yaw.astype(np.float32), vel=vel.astype(np.float32),
        size=size.astype(np.float32), valid=valid, kind=kind,
        target=0, current=cur, lanes=lanes.astype(np.float32), lanes_mask=lanes_mask,
        lane_in_intersection=inter, lane_speed_limit=lspeed.astype(np.float32), lane_successors=succ,
        lane_neighbors=neigh, drivable_polygons=polys.astype(np.float32), drivable_polygons_mask=pmask,
        drivable_polygons_hole=np.array(holes, bool), drivable_bits=pack_bits(cells),
        raster_origin=np.array(r_origin, np.float32), raster_resolution=np.float32(cfg.raster_resolution),
        raster_shape=np.array(r_shape, np.int64),
    )
    meta = ScenarioMeta("synthetic", f"synthetic-{cfg.seed}-{index}", m.family,
                        (float(origin[0]), float(origin[1])))
    info = {"family": m.family, "requested_manoeuvre": wanted, "dropped_agents": dropped}
    return arrays, meta, info


def generate_scenario(config: SyntheticConfig, index: int) -> Scenario:
    """Scenario ``index`` of the synthetic dataset defined by ``config`` (deterministic)."""
    arrays, meta, _ = _generate_arrays(config, int(index))
    return Scenario.create(dt=config.dt, meta=meta, **arrays)


def generate_scenario_info(config: SyntheticConfig, index: int) -> tuple[Scenario, dict]:
    """Like :func:`generate_scenario`, plus generator diagnostics (family, requested manoeuvre,
    number of agents dropped to keep the log collision-free)."""
    arrays, meta, info = _generate_arrays(config, int(index))
    return Scenario.create(dt=config.dt, meta=meta, **arrays), info


def _worker(job: tuple[SyntheticConfig, list[int]]):
    cfg, indices = job
    return [_generate_arrays(cfg, i) for i in indices]


def generate(config: SyntheticConfig, num: int, *, start: int = 0, workers: int = 1,
             progress: bool = False) -> Iterator[Scenario]:
    """Scenarios ``start … start + num - 1`` in order; ``workers > 1`` uses a process pool.

    Work is handed out one scene group at a time (see ``GROUP_SIZE``). Workers are spawned through
    :func:`rectify.processes.spawn_context`, which does not re-run the caller's ``__main__``: the
    first ``gym.make`` builds the default dataset here, from an unguarded script as well. Results
    do not depend on ``workers``.
    """
    if num < 0 or workers < 1:
        raise ValueError(f"generate: num must be >= 0 and workers >= 1, got num={num}, workers={workers}")
    jobs: list[tuple[SyntheticConfig, list[int]]] = []
    for i in range(start, start + num):
        if not jobs or i // GROUP_SIZE != jobs[-1][1][-1] // GROUP_SIZE:
            jobs.append((config, []))
        jobs[-1][1].append(i)
    bar = None
    if progress:
        bar = tqdm(total=num, desc="synthetic", unit="scn")
    try:
        if workers == 1 or len(jobs) < 2:
            results = map(_worker, jobs)
            pool = None
        else:
            # spawn, never fork: a fork of a process whose torch/OpenMP threads hold a lock can
            # deadlock in the child (seen in the test suite); spawned workers start clean
            pool = spawn_context().Pool(workers)
            results = pool.imap(_worker, jobs, chunksize=max(1, min(8, len(jobs) // (workers * 8))))
        try:
            for batch in results:
                for arrays, meta, _ in batch:
                    yield Scenario.create(dt=config.dt, meta=meta, **arrays)
                    if bar is not None:
                        bar.update(1)
        finally:
            if pool is not None:
                pool.terminate()
                pool.join()
    finally:
        if bar is not None:
            bar.close()


# ---------------------------------------------------------------------------------- analysis
def classify_manoeuvre(scenario: Scenario) -> set[str]:
    """What the target does over the logged window, from the log and the lane tokens alone.

    ``"turn"``: heading changes by > 0.6 rad while on an intersection lane; ``"lane_change"``:
    the nearest same-direction lane token switches to a neighbour (of it or of a successor);
    ``"stop"``: speed < 0.5 m/s at some step; ``"brake"``: deceleration > 3 m/s² between steps;
    ``"straight"`` when none of these.
    """
    if scenario.is_batched:
        raise ValueError("classify_manoeuvre takes a single scenario")
    t = int(scenario.target)
    xy = scenario.xy[t].double().numpy()
    yaw = scenario.yaw[t].double().numpy()
    speed = np.linalg.norm(scenario.vel[t].double().numpy(), axis=-1)
    lanes = scenario.lanes.double().numpy()
    lmask = scenario.lanes_mask.numpy()
    succ = scenario.lane_successors.numpy()
    neigh = scenario.lane_neighbors.numpy()
    inter = scenario.lane_in_intersection.numpy()
    seg_h = np.arctan2(*np.moveaxis(np.gradient(lanes, axis=1), -1, 0)[::-1])  # [L, P]
    out: set[str] = set()
    nearest = []
    for k in range(len(xy)):
        d = np.linalg.norm(lanes - xy[k], axis=-1)
        dh = np.abs(wrap_angle(seg_h - yaw[k]))
        d = np.where(lmask & (dh < np.pi / 4), d, np.inf)
        li = int(np.unravel_index(np.argmin(d), d.shape)[0])
        nearest.append(li if np.isfinite(d.min()) and d.min() < 2.5 else -1)
    dyaw = abs(wrap_angle(yaw[-1] - yaw[0]))
    if dyaw > 0.6 and any(li >= 0 and inter[li] for li in nearest):
        out.add("turn")
    for a, b in zip(nearest[:-1], nearest[1:]):
        if a >= 0 and b >= 0 and a != b and not inter[a] and not inter[b]:
            if neigh[a, b] or (neigh[np.nonzero(succ[a])[0], b].any()) or neigh[a, np.nonzero(succ[b])[0]].any():
                out.add("lane_change")
                break
    if speed.min() < 0.5:
        out.add("stop")
    if (np.diff(speed) / scenario.dt).min() < -3.0:
        out.add("brake")
    return out or {"straight"}
