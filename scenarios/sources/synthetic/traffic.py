"""Rule-based traffic on a :class:`~rectify.scenarios.sources.synthetic.maps.SimMap`, vectorised over vehicles.

Each vehicle lives on a simulation lane at arc length ``s`` with speed ``v`` (and, while changing
lanes, a lateral offset that decays along the new lane). Per 0.1 s step:

* **car following** — IDM against the nearest occupant ahead along the vehicle's route (its lane and
  the next lanes it will take, plus connectors leaving the same approach lane near their start),
  and against *virtual* stopped obstacles: stop lines (stop sign not yet served, or a conflicting
  vehicle to yield to) and dead ends (the end of an acceleration lane);
* **curve speed** — the desired speed is capped so that lateral acceleration stays <= 3 m/s²,
  with comfortable braking toward slower connectors ahead;
* **yielding** — before entering a connector a vehicle that is not yet committed (it could still
  stop comfortably) waits while a conflicting connector is occupied, a higher-priority conflicting
  vehicle will arrive within ``YIELD_GAP`` s, or a lower-priority one has committed;
* **lane changes** (once a second, MOBIL-like, the 8 most held-back vehicles) — a vehicle held back by its leader moves to a
  neighbour lane when its own acceleration improves by ``LC_GAIN`` and both new gaps are safe (the
  new follower would brake at most ``LC_SAFE`` m/s²); from an ending lane (on-ramp) the change is
  mandatory with relaxed thresholds. While changing, the vehicle occupies both lanes;
* **safety net** — a vehicle whose centre lies just ahead (lateral overlap) counts as a leader even
  where the lane graph does not connect them (merges at junction exits);
* **inflow** at the map's entry lanes, **outflow** at its exits, broken-down (frozen) vehicles.

Accelerations are clipped to [-7.5, a_max] m/s², so logged kinematics stay plausible (<= 8).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from rectify import idm
from rectify.geometry.frames import wrap_angle
from rectify.idm import MAX_DECEL
from rectify.scenarios.sources.synthetic.maps import SimMap

SIM_DT = 0.1  # seconds per simulation step (10 Hz)
YIELD_GAP = 4.5  # s: a higher-priority vehicle closer than this blocks a yielding one
LC_GAIN = 0.25  # m/s²: acceleration advantage that triggers a discretionary lane change
LC_SAFE = 3.0  # m/s²: the new follower may have to brake at most this hard
DEAD_END_MARGIN = 8.0  # m: vehicles stop this far before the end of a lane that ends
TURN_WEIGHT = 3.0  # relative odds of turning vs going straight at a junction
NEAR_AHEAD = 10.0  # m: reach of the geometric safety-net leader check
INFLOW = 0.22  # vehicles per second per entry lane at density 1


@dataclass
class Log:
    """Logged states at the scenario ``dt`` for every vehicle slot.

    Attributes:
        xy: [T, C, 2] metres (map frame). yaw: [T, C] rad. speed: [T, C] m/s.
        valid: [T, C] bool. lane: [T, C] int64 simulation lane (-1 when invalid).
        size: [C, 2] length, width. frozen: [C] bool broken-down vehicles.
        lane_changes: [T, C] bool a lane change started in ``(t - 1, t]`` (False at t = 0).
    """

    xy: np.ndarray
    yaw: np.ndarray
    speed: np.ndarray
    valid: np.ndarray
    lane: np.ndarray
    size: np.ndarray
    frozen: np.ndarray
    lane_changes: np.ndarray
    kind: np.ndarray | None = None  # [C] AgentKind values (None: all vehicles)

    def window(self, start: int, num: int) -> Log:
        """The ``num`` logged steps from ``start``."""
        sl = slice(start, start + num)
        lc = self.lane_changes[sl].copy()
        lc[0] = False
        return Log(self.xy[sl], self.yaw[sl], self.speed[sl], self.valid[sl], self.lane[sl], self.size,
                   self.frozen, lc, self.kind)

    def with_agents(self, xy, yaw, speed, valid, size, kind: int) -> Log:
        """This log plus extra agents (``xy [T, K, 2]`` …) of one ``kind``, not on any lane."""
        k = xy.shape[1]
        if not k:
            return self
        t = self.xy.shape[0]
        own = np.zeros(self.xy.shape[1], np.int64) if self.kind is None else self.kind
        return Log(np.concatenate([self.xy, xy], 1), np.concatenate([self.yaw, yaw], 1),
                   np.concatenate([self.speed, speed], 1), np.concatenate([self.valid, valid], 1),
                   np.concatenate([self.lane, np.full((t, k), -1, np.int64)], 1),
                   np.concatenate([self.size, size]), np.concatenate([self.frozen, np.zeros(k, bool)]),
                   np.concatenate([self.lane_changes, np.zeros((t, k), bool)], 1),
                   np.concatenate([own, np.full(k, kind, np.int64)]))


def pedestrians(m: SimMap, rng: np.random.Generator, density: float, *, start_s: float, dt: float,
                num_steps: int):
    """Pedestrians walking along the map's sidewalks at constant speed (they never enter the road).

    ``density`` pedestrians per 100 m of sidewalk. Returns ``xy [T, K, 2]``, ``yaw [T, K]``,
    ``speed [T, K]``, ``valid [T, K]``, ``size [K, 2]`` for ``T = num_steps`` logged steps, the
    first at ``start_s`` seconds.
    """
    xs, yaws, sps, vals = [], [], [], []
    time = start_s + np.arange(num_steps) * dt
    for walk in m.sidewalks:
        seg = np.linalg.norm(np.diff(walk, axis=0), axis=1)
        cum = np.concatenate([[0.0], np.cumsum(seg)])
        head = np.arctan2(np.gradient(walk[:, 1]), np.gradient(walk[:, 0]))
        for _ in range(int(rng.poisson(density * cum[-1] / 100.0))):
            s0, v, sign = rng.uniform(0, cum[-1]), rng.uniform(0.9, 1.6), rng.choice([-1.0, 1.0])
            s = s0 + sign * v * time
            ok = (s >= 0) & (s <= cum[-1])
            sc = np.clip(s, 0, cum[-1])
            h = np.interp(sc, cum, np.unwrap(head))
            # Keep to the right of the sidewalk (0.6 m off its centre) in the walking direction.
            side = -0.6 * sign
            xy = np.stack([np.interp(sc, cum, walk[:, 0]) - side * np.sin(h),
                           np.interp(sc, cum, walk[:, 1]) + side * np.cos(h)], -1)
            # Pedestrians do not walk through each other: skip one that would come within 1 m.
            if any((np.linalg.norm(xy - x2, axis=-1)[ok & v2] < 1.0).any() for x2, v2 in zip(xs, vals)):
                continue
            xs.append(xy)
            yaws.append(h + (0.0 if sign > 0 else np.pi))
            sps.append(np.full(num_steps, v))
            vals.append(ok)
    k = len(xs)
    if not k:
        return np.zeros((num_steps, 0, 2)), np.zeros((num_steps, 0)), np.zeros((num_steps, 0)), \
            np.zeros((num_steps, 0), bool), np.zeros((0, 2))
    size = np.stack([rng.uniform(0.5, 0.7, k), rng.uniform(0.5, 0.7, k)], 1)
    return np.stack(xs, 1), np.stack(yaws, 1), np.stack(sps, 1), np.stack(vals, 1), size


class Traffic:
    """The vehicle population of one map (capacity ``capacity`` slots, never reused)."""

    def __init__(self, m: SimMap, rng: np.random.Generator, cfg, capacity: int = 128) -> None:
        self.m, self.rng, self.cfg, self.cap = m, rng, cfg, capacity
        n_l = len(m.lanes)
        self.succ = [la.succ for la in m.lanes]
        # Route choice at junctions: turns weigh TURN_WEIGHT against 1 for going straight on.
        self.succ_cdf = []
        for la in m.lanes:
            w = np.array([1.0 if m.lanes[c].movement == 1 else TURN_WEIGHT for c in la.succ])
            self.succ_cdf.append(np.cumsum(w)[:-1] / w.sum() if len(w) else w)
        self.sib = [np.nonzero(m.sibling[i])[0] for i in range(n_l)]
        self.exit = np.array([la.exit for la in m.lanes], dtype=bool)
        self.stop_sign = np.array([la.stop_sign for la in m.lanes], dtype=bool)
        self.movement = np.array([la.movement for la in m.lanes], dtype=np.int64)
        self.ending = np.array([la.left is not None and la.right is None and not la.exit and not la.succ
                                for la in m.lanes], dtype=bool)
        self.can_change = np.array([la.left is not None or la.right is not None for la in m.lanes], dtype=bool)
        self.lc_flag = np.zeros(capacity, dtype=bool)
        self.entries = np.array([k for k, la in enumerate(m.lanes) if la.entry], dtype=np.int64)
        # Inflow per entry lane (veh/step); minor approaches carry half the major flow.
        self.rates = np.array([INFLOW * cfg.density * SIM_DT * (1.0 if m.lanes[k].major else 0.5)
                               for k in self.entries])
        self.has_sib = np.zeros(capacity, dtype=bool)
        c = capacity
        z = lambda dt=float: np.zeros(c, dtype=dt)  # noqa: E731
        self.n = 0
        self.alive, self.frozen = z(bool), z(bool)
        self.lane, self.s, self.v = z(np.int64), z(), z()
        self.length, self.width = z(), z()
        self.vfac, self.amax, self.bcomf, self.thw, self.s0, self.u = z(), z(), z(), z(), z(), z()
        self.lc, self.lc_d0, self.lc_s0, self.lc_len = z(bool), z(), z(), z()
        self.sec_lane = np.full(c, -1, dtype=np.int64)
        self.sec_r, self.sec_sh = z(), z()
        self.stopped_line, self.committed = z(bool), z(bool)
        self.off = np.full((c, n_l), np.nan)
        self.offs = np.full((c, n_l), np.nan)
        self.dead = np.full(c, np.inf)
        self.conn_next = np.full(c, -1, dtype=np.int64)
        self.owner = np.concatenate([np.arange(c), np.arange(c)])
        self.step_index = 0

    # ------------------------------------------------------------------ population
    def _new_vehicle(self, lane: int, s: float, v: float | None = None, frozen: bool = False) -> int:
        if self.n >= self.cap:
            return -1
        i, rng, cfg = self.n, self.rng, self.cfg
        self.n += 1
        r = rng.random()
        if r < 0.72:
            length, width, fac, amax = rng.uniform(4.0, 4.9), rng.uniform(1.75, 1.95), 1.0, rng.uniform(1.4, 2.6)
        elif r < 0.9:
            length, width, fac, amax = rng.uniform(4.9, 5.6), rng.uniform(1.9, 2.1), 1.0, rng.uniform(1.2, 2.2)
        else:
            length, width, fac, amax = rng.uniform(7.0, 11.0), rng.uniform(2.3, 2.55), 0.88, rng.uniform(0.8, 1.4)
        self.alive[i], self.frozen[i] = True, frozen
        self.lane[i], self.s[i] = lane, s
        self.length[i], self.width[i] = length, width
        self.vfac[i] = fac * float(np.clip(rng.normal(1.0, 0.12 * cfg.speed_spread), 0.65, 1.4))
        self.amax[i], self.bcomf[i] = amax, rng.uniform(1.8, 3.0)
        self.thw[i], self.s0[i] = rng.uniform(1.2, 2.0), rng.uniform(2.0, 3.0)
        self.u[i] = rng.random()
        vd = self.m.speed[lane] * self.vfac[i]
        self.v[i] = 0.0 if frozen else (vd * rng.uniform(0.75, 1.0) if v is None else v)
        self._route(i)
        return i

    def populate(self) -> None:
        """Initial traffic on every populatable lane plus the map's broken-down vehicles."""
        m, rng, dens = self.m, self.rng, self.cfg.density
        for lane, s in m.stopped:
            self._new_vehicle(lane, s, frozen=True)
        for lane, la in enumerate(m.lanes):
            if not la.populate:
                continue
            length = m.length[lane]
            end = length - (6.0 if (la.stop_sign or la.succ and m.in_inter[la.succ[0]]) else 3.0)
            obst = [s for (ln, s) in m.stopped if ln == lane]
            s = float(rng.uniform(3.0, 20.0))
            placed: list[int] = []
            while s < end:
                vd = m.speed[lane] * rng.uniform(0.7, 1.0)
                gap = (4.0 + 1.3 * vd) * (0.45 + rng.exponential(1.0)) / dens
                if all(abs(s - o) > 14.0 for o in obst):
                    i = self._new_vehicle(lane, s)
                    if i < 0:
                        return
                    placed.append(i)
                s += gap + 6.0
            # Make the initial speeds stoppable: behind each vehicle / stop line / obstacle.
            fronts = sorted([(o, 0.0, 3.0) for o in obst]
                            + [(self.s[i], 0.0, self.length[i]) for i in placed], reverse=True)
            must_stop = la.stop_sign or not la.succ or (la.succ and m.in_inter[la.succ[0]])
            lead_s, lead_v = (length, 0.0) if must_stop else (np.inf, np.inf)
            for i in sorted(placed, key=lambda k: -self.s[k]):
                gap = lead_s - self.s[i] - 6.0
                self.v[i] = min(self.v[i], np.sqrt(lead_v ** 2 + 2 * 2.5 * max(gap, 0.0)))
                lead_s, lead_v = self.s[i], self.v[i]
                for o, _, _ in fronts:  # obstacles between
                    if o > self.s[i] and o - self.s[i] < 60.0:
                        self.v[i] = min(self.v[i], np.sqrt(2 * 2.5 * max(o - self.s[i] - 8.0, 0.0)))

    def _spawn(self) -> None:
        m, rng = self.m, self.rng
        draws = rng.random(len(self.entries))
        for lane in self.entries[draws < self.rates]:
            on = self.alive[: self.n] & ((self.lane[: self.n] == lane) | (self.sec_lane[: self.n] == lane))
            v = m.speed[lane] * rng.uniform(0.75, 1.0)
            if on.any():
                k = np.nonzero(on)[0]
                first = k[np.argmin(self.s[k])]
                gap = self.s[first] - self.length[first] / 2
                if gap < 10.0 + 1.4 * v:
                    continue
                # Never spawn into an emergency stop (e.g. a queue or a broken-down car ahead).
                v = min(v, self.v[first] + 2.0, np.sqrt(self.v[first] ** 2 + 2 * 2.0 * max(gap - 8.0, 0.0)))
            self._new_vehicle(lane, 0.0, v)

    # ------------------------------------------------------------------ routes
    def _next(self, i: int, lane: int) -> int:
        """The successor vehicle ``i`` takes after ``lane`` (fixed by its route draw ``u``)."""
        succ = self.succ[lane]
        if not succ:
            return -1
        if len(succ) == 1:
            return succ[0]
        return succ[int(np.searchsorted(self.succ_cdf[lane], self.u[i], side="right"))]

    def _route(self, i: int) -> None:
        """Refresh the look-ahead rows of vehicle ``i`` (lanes ahead on its route and their offsets)."""
        m = self.m
        row = self.off[i]
        rows = self.offs[i]
        row[:] = np.nan
        rows[:] = np.nan
        lane = int(self.lane[i])
        row[lane] = 0.0
        off, dead = 0.0, np.inf
        nxt = self._next(i, lane)
        self.conn_next[i] = nxt if nxt >= 0 and m.in_inter[nxt] else -1
        for _ in range(4):
            nxt = self._next(i, lane)
            if nxt < 0:
                if not self.exit[lane]:
                    dead = off + m.length[lane]
                break
            off += m.length[lane]
            row[nxt] = off
            for sb in self.sib[nxt]:
                rows[sb] = off
            lane = nxt
            if off > 150.0:
                break
        self.dead[i] = dead
        self.has_sib[i] = bool(np.isfinite(rows).any())

    # ------------------------------------------------------------------ dynamics
    def _idm(self, idx, v, gap, v_lead, v0):
        return idm.acceleration(v, gap, v_lead, v0, self.amax[idx], self.bcomf[idx], self.s0[idx], self.thw[idx])

    def _idm1(self, i: int, v: float, gap: float, v_lead: float, v0: float) -> float:
        """IDM for one vehicle (float64 scalars)."""
        return float(idm.acceleration(np.float64(v), np.float64(gap), np.float64(v_lead), np.float64(v0),
                                      self.amax[i], self.bcomf[i], self.s0[i], self.thw[i]))

    def _entries(self):
        """Lane occupancies of the live vehicles: primary, then the old lane of lane changers."""
        a = np.nonzero(self.alive[: self.n])[0]
        sec = a[self.sec_lane[a] >= 0]
        lane = np.concatenate([self.lane[a], self.sec_lane[sec]])
        s = np.concatenate([self.s[a], self.s[sec] * self.sec_r[sec] + self.sec_sh[sec]])
        owner = np.concatenate([a, sec])
        return lane, s, np.ones(len(owner), bool), owner

    def _leaders(self, idx, e_lane, e_s, e_ok, e_owner):
        """Gap (m, bumper to bumper) and speed of the nearest occupant ahead on each route."""
        el = np.maximum(e_lane, 0)
        e_len = self.length[e_owner]
        e_v = self.v[e_owner]
        si = self.s[idx][:, None]
        half = (self.length[idx][:, None] + e_len[None]) / 2
        ok = e_ok[None] & (e_owner[None] != idx[:, None])
        ahead = self.off[idx][:, el] + e_s[None] - si
        gap = np.where(ok & (ahead > 0), ahead - half, np.inf)
        sib = np.nonzero(self.has_sib[idx])[0]
        if len(sib):
            r = idx[sib]
            ahead2 = self.offs[r][:, el] + e_s[None] - si[sib]
            gap2 = np.where(ok[sib] & (ahead2 > 0) & (e_s[None] < 12.0), ahead2 - half[sib], np.inf)
            gap[sib] = np.fmin(gap[sib], gap2)
        j = np.argmin(gap, axis=1)
        g = gap[np.arange(len(idx)), j]
        return g, np.where(np.isfinite(g), e_v[j], 0.0)

    def step(self) -> None:
        m = self.m
        n = self.n
        self._spawn()
        n = self.n
        idx = np.nonzero(self.alive[:n] & ~self.frozen[:n])[0]
        if len(idx):
            e_lane, e_s, e_ok, e_owner = self._entries()
            g, vl = self._leaders(idx, e_lane, e_s, e_ok, e_owner)
            # Safety net for merges and crossings the lane graph does not see: any vehicle whose
            # centre lies just ahead in this vehicle's heading frame counts as a leader too.
            g2, vl2 = self._near_ahead(idx)
            closer = g2 < g
            g, vl = np.where(closer, g2, g), np.where(closer, vl2, vl)
            lane, s, v, ln = self.lane[idx], self.s[idx], self.v[idx], self.length[idx]
            # Virtual stopped obstacles: dead end of the route, stop lines.
            g_obs = self.dead[idx] - s - ln / 2 - DEAD_END_MARGIN
            blocked = self._blocked(idx)
            dist_line = m.length[lane] - s - ln / 2 - 0.3
            g_obs = np.where(blocked, np.minimum(g_obs, dist_line), g_obs)
            use = g_obs < g
            g = np.where(use, g_obs, g)
            vl = np.where(use, 0.0, vl)
            # Desired speed capped by curves on this lane and ahead.
            v0 = m.speed[lane] * self.vfac[idx]
            v0 = np.minimum(v0, m.curve_speed[lane])
            rel = self.off[idx] - s[:, None]
            cap = np.sqrt(m.curve_speed[None] ** 2 + 2 * 2.0 * np.maximum(rel, 0.0))
            v0 = np.minimum(v0, np.nanmin(np.where(rel > 0, cap, np.inf), axis=1))
            acc = np.clip(self._idm(idx, v, g, vl, v0), -MAX_DECEL, self.amax[idx])
            v_new = np.maximum(v + acc * SIM_DT, 0.0)
            self.s[idx] = s + (v + v_new) / 2 * SIM_DT
            self.v[idx] = v_new
            # Stop-sign bookkeeping and commitment to enter the junction.
            near = dist_line < 3.0
            self.stopped_line[idx] |= near & (v_new < 0.3) & (self.conn_next[idx] >= 0)
            can_go = (~self.stop_sign[lane] | self.stopped_line[idx]) & ~blocked
            brake_dist = v_new ** 2 / (2 * 3.0) + 1.0
            self.committed[idx] |= can_go & (self.conn_next[idx] >= 0) & (dist_line < brake_dist)
            self._advance(idx)
            self._lane_change_progress(idx)
            if self.step_index % 10 == 0:
                self._lane_changes(idx)
        self.step_index += 1

    def _near_ahead(self, idx):
        """Gap and speed of the nearest live vehicle within ``NEAR_AHEAD`` m ahead, lateral
        overlap (plus 0.3 m), in the heading frame of each vehicle in ``idx``."""
        xy, yaw, sp, valid = self.state()
        a = np.nonzero(valid)[0]
        c, s = np.cos(yaw[idx]), np.sin(yaw[idx])
        d = xy[a][None] - xy[idx][:, None]  # [M, K, 2]
        lon = d[..., 0] * c[:, None] + d[..., 1] * s[:, None]
        lat = -d[..., 0] * s[:, None] + d[..., 1] * c[:, None]
        half_w = (self.width[idx][:, None] + self.width[a][None]) / 2 + 0.3
        gap = lon - (self.length[idx][:, None] + self.length[a][None]) / 2
        ok = (lon > 0) & (np.abs(lat) < half_w) & (gap < NEAR_AHEAD) & (a[None] != idx[:, None])
        gap = np.where(ok, gap, np.inf)
        j = np.argmin(gap, axis=1)
        g = gap[np.arange(len(idx)), j]
        # The other's speed along this vehicle's heading (a crossing vehicle counts as stopped).
        dyaw = yaw[a][j] - yaw[idx]
        return g, np.where(np.isfinite(g), np.maximum(sp[a][j] * np.cos(dyaw), 0.0), 0.0)

    def _blocked(self, idx) -> np.ndarray:
        """Whether each vehicle must hold at its stop line this step."""
        m, n = self.m, self.n
        c = self.conn_next[idx]
        wants = (c >= 0) & ~self.committed[idx]
        out = wants & self.stop_sign[self.lane[idx]] & ~self.stopped_line[idx]
        if not wants.any():
            return out
        w = idx[wants]
        cw = c[wants]
        alive = self.alive[:n]
        lanes_all = self.lane[:n]
        inside = (m.conflict[cw][:, lanes_all] & alive[None]).any(axis=1)
        sec = self.sec_lane[:n]
        inside |= (m.conflict[cw][:, np.maximum(sec, 0)] & (alive & (sec >= 0))[None]).any(axis=1)
        cj = self.conn_next[:n]
        has = (cj >= 0) & alive
        cjc = np.maximum(cj, 0)
        dist_j = m.length[lanes_all] - self.s[:n]
        soon = has & (dist_j / np.maximum(self.v[:n], 0.5) < YIELD_GAP) & (dist_j < 90.0)
        high = m.higher[cw][:, cjc] & soon[None]
        low_committed = m.conflict[cw][:, cjc] & (has & self.committed[:n])[None]
        others = (np.arange(n)[None] != w[:, None])
        approach = ((high | low_committed) & others).any(axis=1)
        out[wants] |= inside | approach
        return out

    def _advance(self, idx) -> None:
        m = self.m
        over = idx[self.s[idx] >= m.length[self.lane[idx]]]
        for i in over:
            while self.alive[i] and self.s[i] >= m.length[self.lane[i]]:
                lane = int(self.lane[i])
                nxt = self._next(i, lane)
                if nxt < 0:
                    if self.exit[lane]:
                        self.alive[i] = False
                    else:
                        self.s[i], self.v[i] = m.length[lane] - 1e-3, 0.0
                        break
                    break
                self.s[i] -= m.length[lane]
                self.lane[i] = nxt
                self.lc[i] = False
                self.sec_lane[i] = -1
                self.stopped_line[i] = False
                self.committed[i] = False
                self._route(i)

    def _lane_change_progress(self, idx) -> None:
        act = idx[self.lc[idx]]
        if not len(act):
            return
        p = (self.s[act] - self.lc_s0[act]) / self.lc_len[act]
        self.sec_lane[act[p >= 0.65]] = -1
        self.lc[act[p >= 1.0]] = False

    def _lane_changes(self, idx) -> None:
        m = self.m
        cand = idx[~self.lc[idx] & ~m.in_inter[self.lane[idx]]]
        if not len(cand):
            return
        e_lane, e_s, e_ok, e_owner = self._entries()
        e_len = self.length[e_owner]
        e_v = self.v[e_owner]
        g, vl = self._leaders(cand, e_lane, e_s, e_ok, e_owner)
        v = self.v[cand]
        v0 = m.speed[self.lane[cand]] * self.vfac[cand]
        a_cur = self._idm(cand, v, g, vl, v0)
        a_free = self._idm(cand, v, np.full(len(cand), np.inf), vl, v0)
        # Mandatory: the lane ends ahead (acceleration lane). Discretionary: held back by a leader.
        mand = (self.dead[cand] - self.s[cand] < 200.0) & self.ending[self.lane[cand]]
        queued = (vl < 0.5) & (g < 25.0)  # e.g. behind a broken-down vehicle
        disc = (g < 60.0) & ((v >= 3.0) | queued) & (a_free - a_cur > LC_GAIN) & self.can_change[self.lane[cand]]
        pick = np.nonzero(mand | disc)[0]
        if not len(pick):
            return
        pick = pick[np.argsort(-(a_free - a_cur)[pick] - 100.0 * mand[pick], kind="stable")[:8]]
        cand, g, vl, v, v0, a_cur, mand = cand[pick], g[pick], vl[pick], v[pick], v0[pick], a_cur[pick], mand[pick]
        for k, i in enumerate(cand):
            lane = int(self.lane[i])
            la = m.lanes[lane]
            mandatory = bool(mand[k])
            for side in (la.left, la.right):
                if side is None:
                    continue
                other, ratio, shift = side
                sb = self.s[i] * ratio + shift
                lc_len = max(14.0, 2.6 * v[k])
                if sb < 2.0 or sb + lc_len + 8.0 > m.length[other] or self.s[i] + 0.5 * lc_len + 4.0 > m.length[lane]:
                    continue
                on = e_ok & (e_lane == other) & (e_owner != i)
                if on.any():
                    rel = e_s[on] - sb
                    half = (self.length[i] + e_len[on]) / 2
                    front, back = rel > 0, rel <= 0
                    gl = np.min(np.where(front, rel - half, np.inf))
                    vlead = e_v[on][np.argmin(np.where(front, rel, np.inf))] if front.any() else 0.0
                    if back.any():
                        jb = np.argmax(np.where(back, rel, -np.inf))
                        gf = -rel[jb] - half[jb]
                        f = int(e_owner[on][jb])
                    else:
                        gf, f = np.inf, -1
                else:
                    gl, vlead, gf, f = np.inf, 0.0, np.inf, -1
                safe_b = 4.5 if mandatory else LC_SAFE
                if gl < 2.0 + 0.3 * v[k] or gf < 2.5:
                    continue
                a_new = self._idm1(i, float(v[k]), float(gl), float(vlead), float(v0[k]))
                if f >= 0:
                    a_f = self._idm1(f, float(self.v[f]), float(gf), float(v[k]), float(m.speed[other] * self.vfac[f]))
                    if a_f < -safe_b:
                        continue
                if not mandatory and a_new - a_cur[k] < LC_GAIN:
                    continue
                if a_new < -safe_b:
                    continue
                self._start_lane_change(i, lane, other, ratio, shift, sb, lc_len)
                break

    def _start_lane_change(self, i, lane, other, ratio, shift, sb, lc_len) -> None:
        m = self.m
        # Project the current position onto the new lane (the proportional guess ``sb`` is off by
        # up to a few metres on S-curves), then keep the lateral offset to decay along it.
        p_old = self._xy_of(np.array([lane]), np.array([self.s[i]]))[0]
        g = int(sb / m.spacing[other])
        lo, hi = max(g - 10, 0), min(g + 11, int(m.count[other]) - 1)
        seg = m.pts[m.start[other] + lo: m.start[other] + hi + 1]
        k = lo + int(np.argmin(np.linalg.norm(seg - p_old, axis=1)))
        k = min(k, int(m.count[other]) - 2)
        j = int(m.start[other] + k)
        h = m.heading[j]
        tang = np.array([np.cos(h), np.sin(h)])
        sb = float(np.clip(k * m.spacing[other] + (p_old - m.pts[j]) @ tang, 0.0, m.length[other]))
        j = int(m.start[other] + min(int(sb / m.spacing[other]), m.count[other] - 2))
        base = self._xy_of(np.array([other]), np.array([sb]))[0]
        h = m.heading[j]
        d0 = float((p_old - base) @ np.array([-np.sin(h), np.cos(h)]))
        # Secondary occupancy of the old lane: s_old = (s_new - sb) / ratio + s_old_now.
        self.sec_lane[i], self.sec_r[i], self.sec_sh[i] = lane, 1.0 / ratio, self.s[i] - sb / ratio
        self.lane[i], self.s[i] = other, sb
        self.lc[i], self.lc_d0[i], self.lc_s0[i], self.lc_len[i] = True, d0, sb, lc_len
        self.stopped_line[i] = self.committed[i] = False
        self.lc_flag[i] = True
        self._route(i)

    # ------------------------------------------------------------------ geometry of states
    def _xy_of(self, lane, s):
        m = self.m
        f = s / m.spacing[lane]
        i0 = np.clip(np.floor(f).astype(np.int64), 0, m.count[lane] - 2)
        fr = np.clip(f - i0, 0.0, 1.0)[:, None]
        j = m.start[lane] + i0
        return m.pts[j] * (1 - fr) + m.pts[j + 1] * fr

    def state(self):
        """Current ``(xy [C, 2], yaw [C], speed [C], valid [C])`` of every slot (map frame)."""
        m, c = self.m, self.cap
        xy, yaw, sp = np.zeros((c, 2)), np.zeros(c), np.zeros(c)
        valid = self.alive.copy()
        idx = np.nonzero(valid)[0]
        if len(idx):
            lane, s = self.lane[idx], self.s[idx]
            f = s / m.spacing[lane]
            i0 = np.clip(np.floor(f).astype(np.int64), 0, m.count[lane] - 2)
            fr = np.clip(f - i0, 0.0, 1.0)
            j = m.start[lane] + i0
            p = m.pts[j] * (1 - fr[:, None]) + m.pts[j + 1] * fr[:, None]
            dh = wrap_angle(m.heading[j + 1] - m.heading[j])
            h = m.heading[j] + fr * dh
            lc = self.lc[idx]
            q = np.clip((s - self.lc_s0[idx]) / np.maximum(self.lc_len[idx], 1e-6), 0.0, 1.0)
            d = np.where(lc, self.lc_d0[idx] * (1 - (3 * q ** 2 - 2 * q ** 3)), 0.0)
            slope = np.where(lc, -self.lc_d0[idx] * 6 * q * (1 - q) / np.maximum(self.lc_len[idx], 1e-6), 0.0)
            p = p + d[:, None] * np.stack([-np.sin(h), np.cos(h)], axis=1)
            xy[idx] = p
            yaw[idx] = h + np.arctan(slope)
            sp[idx] = self.v[idx] * np.sqrt(1 + slope ** 2)
        return xy, yaw, sp, valid


def simulate(m: SimMap, rng: np.random.Generator, cfg, *, warmup_s: float, dt: float, num_steps: int) -> Log:
    """Populate ``m``, run ``warmup_s`` seconds, then log ``num_steps`` states every ``dt`` seconds."""
    every = int(round(dt / SIM_DT))
    tr = Traffic(m, rng, cfg)
    tr.populate()
    warm = int(round(warmup_s / SIM_DT))
    for _ in range(warm):
        tr.step()
    c = tr.cap
    xy = np.zeros((num_steps, c, 2))
    yaw, sp = np.zeros((num_steps, c)), np.zeros((num_steps, c))
    valid = np.zeros((num_steps, c), dtype=bool)
    lane = np.full((num_steps, c), -1, dtype=np.int64)
    lc = np.zeros((num_steps, c), dtype=bool)
    for t in range(num_steps):
        if t:
            for _ in range(every):
                tr.step()
        xy[t], yaw[t], sp[t], valid[t] = tr.state()
        lane[t] = np.where(valid[t], tr.lane, -1)
        lc[t] = tr.lc_flag & (t > 0)
        tr.lc_flag[:] = False
    size = np.stack([tr.length, tr.width], axis=1)
    return Log(xy, yaw, sp, valid, lane, size, tr.frozen.copy(), lc)
