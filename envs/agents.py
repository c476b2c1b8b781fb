"""Reactive surrounding agents (``SimConfig.agents="reactive"``): pure batched torch functions.

With ``agents="log"`` (the default, the paper's setting) every agent other than the target replays
its log. With ``"reactive"`` every non-target **vehicle** follows its own logged path and slows
down for whatever deviates from the log ahead of it; pedestrians, cyclists and static objects, and
every agent at steps where its log is not valid, replay the log.

Route. An agent's route is the polyline of its logged positions (invalid steps filled with the
last valid position, before the first valid one with the first), continued straight along its last
valid logged heading for :data:`ROUTE_EXTENSION` metres after its last valid step. The agent's
simulated state is its *lag* ``λ ≥ 0`` (metres behind its logged arc length ``L_t``) and its *speed
deficit* ``D ≥ 0`` (m/s below its logged speed); its pose is the route interpolated at arc length
``L_t − λ`` (position and logged heading interpolated between the logged samples, so the heading
follows the route, and ``λ = 0`` gives the logged pose exactly).

Speed. The logged speed over ``(t, t+1]`` is ``u_t = (L_{t+1} − L_t) / dt``; the agent drives at
``w_t = u_t − D_t`` — never faster than its log — with

    D_t = max(0, D_{t−1} + dt · (a · E_t − a · max(0, 1 − (w_{t−1} / u_{t−1})^δ)))

clipped so that ``w_t ≥ min(u_t, w_{t−1} − MAX_DECEL · dt)`` (braking at most
:data:`rectify.idm.MAX_DECEL` = 7.5 m/s² beyond what the log itself does) and ``w_t ≥ 0`` (never
backwards). The second term is IDM's free-road term toward the logged speed: after an obstacle
clears, the agent regains its logged speed (its lag stays: it never drives faster than its log).

Exactness (react to the deviation, not to the bare gap). ``E_t`` is the *excess IDM interaction*
over the obstacles ahead: for each candidate obstacle ``o`` the IDM interaction term
``(s*(v, v − v_o) / gap)²`` (:func:`rectify.idm.interaction`) is evaluated twice — in the simulated
world (the agent's simulated arc length and speed, the obstacle's simulated pose and velocity) and
in the logged world (both on their logs at the same time step) — and ``E_t = max_o max(0,
I_sim − I_log)``. So the agent brakes only for the extra closing that deviations create (the
target behind its log or cutting in, a reactive leader that slowed, its own lag bringing a replayed
crossing object in front of it); with everything on its log ``I_sim = I_log``, ``D = λ = 0`` and
every agent reproduces its log exactly — also on real logs whose gaps are far below IDM's desired
gap. An obstacle the agent overtakes or that drives into its back (behind its centre on the route)
is never a leader: rear-end collisions by the target stay collisions.

Leader search, batched (no loop over agents): candidates are the :data:`NUM_CANDIDATES` nearest
valid obstacles within :data:`LOOKAHEAD` m in front of the agent (the simulated target and every
other valid agent), each projected onto :data:`SEARCH_SEGMENTS` route segments around the arc
length ``s + |Δ|`` (its along-route distance is at least the straight one); an obstacle is *on the route* where its box reaches within the agent's half
width (+ :data:`LATERAL_MARGIN`) of the route, and its gap is the arc-length distance minus the
agent's half length and the obstacle's extent along the route. The target is seen at its next
executed pose (its motion over the step is known), other agents at their current pose.

Integration: one explicit step per scenario ``dt`` (no sub-steps): the speed is piecewise constant
over each logged interval, so an undisturbed agent covers exactly its logged arc length, and the
deceleration cap makes braking over a step stay within ``MAX_DECEL``. IDM parameters:
:data:`rectify.idm.REACTIVE` (Waymax's ``IDMRoutePolicy`` defaults: a = 2 m/s², b = 4 m/s²,
s0 = 2 m, T = 2 s, δ = 4).

Gradients: the agents' states are functions of the target's executed poses; the core detaches them
in detached mode (like the target's trajectory) and keeps them in the graph for CL+Diff.
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass

import torch
from rectify import idm
from rectify.scenarios.schema import AgentKind, Scenario

Tensor = torch.Tensor
AGENT_MODES = ("log", "reactive")
ROUTE_EXTENSION = 100.0  # m: straight continuation of a route after the agent's last valid step
LOOKAHEAD = 80.0  # m: obstacles farther than this (centre distance) are not candidates
NUM_CANDIDATES = 4  # nearest obstacles in front considered per agent
SEARCH_SEGMENTS = 3  # route segments searched per candidate
LATERAL_MARGIN = 0.2  # m: extra lateral reach of the agent's swept box along its route


@dataclass(frozen=True)
class AgentSim:
    """The simulated surrounding agents of a batch ``[B, A]`` (T = the log's steps).

    Everything that depends on the log alone is laid out once by :func:`init_agents` (once per
    episode) in the shape :func:`reactive_step` reads it: whole rows of a per-step table, and
    field-major route nodes, so that a step gathers contiguous blocks instead of recomputing
    routes, masks and indices (see docs/PERFORMANCE.md).

    Attributes:
        track: [B, A, T, 5] simulated ``(x, y, yaw, vx, vy)`` (the log where not simulated or
            replayed; the velocity is the logged one less the speed deficit along the heading);
            :attr:`xy`, :attr:`yaw`, :attr:`vel` are views of it.
        motion: [B, A, 2] ``(lag, deficit)`` at the state's time step: metres behind the logged
            arc length and m/s below the logged speed over the last step (:attr:`lag`,
            :attr:`deficit`).
        steps: [B, T, A, 13] per step ``t`` of the log (time-major: a step reads one block per
            scenario): ``(movable, valid, u_{t−1}, u_t, x_t,
            y_t, L_t, L_{t+1}, x, y, yaw, vx, vy at t + 1)`` — ``movable``: the agent may react
            over ``(t, t+1]`` (reactive and valid at both ends); ``u_t`` the logged speed over
            ``(t, t+1]`` (0 at the last step; ``u_{t−1}`` is ``u_t`` where step ``t − 1`` is not
            valid); ``L`` the logged arc length; poses the route's (invalid steps filled).
        route: [12, B·A·(T + 1)] route nodes field-major: node ``i`` of agent row ``b·A + a`` at
            column ``(b·A + a)·(T + 1) + i`` (the last node: the end of the straight extension),
            fields ``(L, x, y, ΔL, Δx, Δy, 1/|Δxy|², unit Δxy, yaw, max(ΔL, 1e-9), wrap(Δyaw))``
            with the increments those of the segment to node ``i + 1``; :attr:`route_xy`, :attr:`route_s`,
            :attr:`arc` are views of it.
        reactive: [B, A] bool: the agent may react (non-target vehicle with a valid step).
        half_size: [2, B, A + 1] half length and width of every agent and, last, the target.
        pair_ok: [B·A, A + 1] bool: obstacle slot ``o`` may lead agent row ``b·A + a`` (not itself,
            not the target's own slot: the simulated target stands in as slot ``A``).
        target_log: [B, T, 4] the logged target ``(x, y, vx, vy)``, the velocity a backward
            difference (the convention of the simulated target's).
        track_base: [B, A] int64: the flat row of step 0 in ``track``.
    """

    track: Tensor
    motion: Tensor
    steps: Tensor
    route: Tensor
    reactive: Tensor
    half_size: Tensor
    pair_ok: Tensor
    target_log: Tensor
    track_base: Tensor

    xy = property(lambda self: self.track[..., 0:2])
    yaw = property(lambda self: self.track[..., 2])
    vel = property(lambda self: self.track[..., 3:5])
    lag = property(lambda self: self.motion[..., 0])
    deficit = property(lambda self: self.motion[..., 1])
    arc = property(lambda self: self.route[0].view(*self.reactive.shape, -1))  # [B, A, T + 1]
    route_s = arc
    route_xy = property(lambda self: self.route[1:3].view(2, *self.reactive.shape, -1).permute(1, 2, 3, 0))
    log_speed = property(lambda self: self.steps[..., 3].transpose(1, 2))  # [B, A, T]

    def replace(self, **changes) -> AgentSim:
        return dataclasses.replace(self, **changes)

    def detach(self) -> AgentSim:
        return self.replace(track=self.track.detach(), motion=self.motion.detach())

    def progress(self, time_index: Tensor) -> Tensor:
        """[B, A] arc length along the route at ``time_index [B]``."""
        return _at(self.route_s, time_index) - self.lag


def check_mode(agents: str) -> None:
    if agents not in AGENT_MODES:
        raise ValueError(f"agents must be one of {AGENT_MODES}, got {agents!r}")


def _at(x: Tensor, t: Tensor) -> Tensor:
    """``x[b, :, t[b]]`` for ``x [B, A, T, ...]`` and ``t [B]`` → ``[B, A, ...]``."""
    bsz, a = x.shape[:2]
    idx = t.reshape(bsz, 1, 1, *([1] * (x.dim() - 3))).expand(bsz, a, 1, *x.shape[3:])
    return x.gather(2, idx).squeeze(2)


def _wrap(a: Tensor) -> Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def init_agents(scenario: Scenario) -> AgentSim:
    """Routes, step tables and on-log states of a batched scenario's agents (the ``reset`` of
    reactive agents: everything :func:`reactive_step` reads from the log, computed once)."""
    xy, yaw, valid = scenario.xy, scenario.yaw, scenario.valid
    bsz, a, t_len = valid.shape
    dev = xy.device
    ar = torch.arange(t_len, device=dev)
    vi = torch.where(valid, ar, -1)
    ffill = vi.cummax(-1).values
    first = valid.to(torch.int64).argmax(-1, keepdim=True)
    idx = torch.where(ffill < 0, first, ffill)  # [B, A, T]
    nodes = xy.gather(2, idx[..., None].expand(-1, -1, -1, 2))
    r_yaw = yaw.gather(2, idx)
    last = torch.where(valid.any(-1), vi.max(-1).values, 0)  # [B, A]
    last_xy = xy.gather(2, last[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
    last_yaw = yaw.gather(2, last[..., None]).squeeze(2)
    heading = torch.stack((torch.cos(last_yaw), torch.sin(last_yaw)), -1)
    ar1 = torch.arange(t_len + 1, device=dev)
    beyond = (ar1[None, None] - last[..., None]).clamp_min(0).to(xy.dtype)  # [B, A, T + 1]
    reach = ROUTE_EXTENSION * beyond / (t_len - last).clamp_min(1)[..., None].to(xy.dtype)
    ext = last_xy[:, :, None] + heading[:, :, None] * reach[..., None]
    nodes = torch.cat((nodes, nodes[:, :, -1:]), 2)
    route_xy = torch.where((beyond > 0)[..., None], ext, nodes)
    seg = torch.linalg.vector_norm(route_xy[:, :, 1:] - route_xy[:, :, :-1], dim=-1)
    route_s = torch.cat((seg.new_zeros(bsz, a, 1), seg.cumsum(-1)), -1)
    log_speed = torch.cat(((route_s[:, :, 1:t_len] - route_s[:, :, :t_len - 1]) / scenario.dt,
                           seg.new_zeros(bsz, a, 1)), -1)
    reactive = (scenario.kind == int(AgentKind.VEHICLE)) & valid.any(-1)
    b_idx = torch.arange(bsz, device=dev)
    reactive[b_idx, scenario.target] = False

    def shift(x: Tensor) -> Tensor:  # [B, A, T, ...] at t + 1 (the last step repeated: never read)
        return torch.cat((x[:, :, 1:], x[:, :, -1:]), 2)

    valid_next = shift(valid)
    valid_prev = torch.cat((torch.zeros_like(valid[:, :, :1]), valid[:, :, :-1]), 2)
    u_prev = torch.where(valid_prev, torch.cat((log_speed[:, :, :1], log_speed[:, :, :-1]), 2), log_speed)
    pose_next = shift(torch.cat((route_xy[:, :, :t_len], r_yaw[..., None], scenario.vel), -1))
    f = xy.dtype
    steps = torch.cat(((reactive[..., None] & valid & valid_next)[..., None].to(f), valid[..., None].to(f),
                       u_prev[..., None], log_speed[..., None], route_xy[:, :, :t_len], route_s[:, :, :t_len, None],
                       route_s[:, :, 1:, None], pose_next), -1)  # [B, A, T, 13]
    # per node i the segment (i, i + 1): its increments and inverse squared length, the constants
    # of every projection and interpolation (0 after the last node: never read)
    node_yaw = torch.cat((r_yaw, r_yaw[:, :, -1:]), 2)
    d_s = torch.cat((route_s[:, :, 1:] - route_s[:, :, :-1], seg.new_zeros(bsz, a, 1)), 2)
    d_xy = torch.cat((route_xy[:, :, 1:] - route_xy[:, :, :-1], seg.new_zeros(bsz, a, 1, 2)), 2)
    inv = 1.0 / (d_xy[..., 0] * d_xy[..., 0] + d_xy[..., 1] * d_xy[..., 1]).clamp_min(1e-12)
    d_yaw = _wrap(torch.cat((node_yaw[:, :, 1:] - node_yaw[:, :, :-1], seg.new_zeros(bsz, a, 1)), 2))
    unit = d_xy * inv.sqrt()[..., None]
    route = torch.cat((route_s[..., None], route_xy, d_s[..., None], d_xy, inv[..., None], unit, node_yaw[..., None],
                       d_s.clamp_min(1e-9)[..., None], d_yaw[..., None]), -1)  # [B, A, T + 1, 12]
    track = torch.cat((xy, yaw[..., None], scenario.vel), -1)
    size = scenario.size
    half_size = (torch.cat((size, size[b_idx, scenario.target][:, None]), 1) / 2).permute(2, 0, 1).contiguous()
    not_target = ~torch.nn.functional.one_hot(scenario.target, a + 1).bool()  # [B, A + 1]
    not_self = ~torch.eye(a, a + 1, dtype=torch.bool, device=dev)
    t_xy = xy.gather(1, scenario.target.reshape(bsz, 1, 1, 1).expand(bsz, 1, t_len, 2)).squeeze(1)
    t_vel = torch.cat((t_xy[:, :1], t_xy[:, 1:] - t_xy[:, :-1]), 1) / scenario.dt  # step 0: never read
    return AgentSim(track=track, motion=xy.new_zeros(bsz, a, 2), steps=steps.transpose(1, 2).contiguous(),
                    route=route.reshape(-1, route.shape[-1]).t().contiguous(), reactive=reactive, half_size=half_size,
                    pair_ok=(not_target[:, None] & not_self).reshape(bsz * a, a + 1),
                    target_log=torch.cat((t_xy, t_vel), -1),
                    track_base=torch.arange(bsz * a, device=dev).reshape(bsz, a) * t_len)


def with_agents(scenario: Scenario, agents: AgentSim | None) -> Scenario:
    """The scenario as the simulation sees it: agents' tracks replaced by the simulated ones."""
    if agents is None:
        return scenario
    out = copy.copy(scenario)  # same shapes and dtypes as the validated log: skip re-validation
    for name in ("xy", "yaw", "vel"):
        object.__setattr__(out, name, getattr(agents, name))
    return out


def reactive_step(agents: AgentSim, scenario: Scenario, t: Tensor, target_next: tuple[Tensor, Tensor, Tensor],
                  params: idm.IDMParams = idm.REACTIVE) -> AgentSim:
    """Advance every reactive agent from step ``t [B]`` to ``t + 1``.

    The agents that can move this step (reactive, valid at ``t`` and ``t + 1``) and can see a
    deviation (they lag, have the simulated target within ``LOOKAHEAD`` (+ 1 m), or share the
    scene with a lagging agent) are gathered into rows ``[N]`` first (one ``nonzero``):
    pedestrians, static objects, padding and undisturbed traffic cost nothing, exactly (they stay
    on their logs: everything else they could see is on its log in both worlds).

    Cost: a fixed number of batched kernels (no loop over agents or candidates; a 2-step
    min-chain over the searched segments). Most act on ``[S, 2, N, K]`` (segments × the
    simulated and logged worlds × rows × candidates), laid out field-major and contiguous: on a
    CPU these kernels cost their launch, so every quantity is computed once, per component (a
    reduction over a dimension of 2 costs more than two multiplies), see docs/PERFORMANCE.md.

    Args:
        agents: the agents' state at ``t``.
        scenario: the batched logs.
        t: [B] int64 current step (``t + 1 < T``).
        target_next: the simulated target at ``t + 1``: ``(xy [B, 2], yaw [B], vel [B, 2])``, the
            velocity a backward difference (as :attr:`AgentSim.target_log`'s).
    """
    dt = scenario.dt
    bsz, a_n, t_len = scenario.valid.shape
    dev = agents.track.device
    n_s = agents.steps.shape[-1]
    track_rows = agents.track.reshape(-1, 5)
    lg = agents.steps.reshape(bsz * t_len, -1).index_select(0, torch.arange(bsz, device=dev) * t_len + t)
    lg = lg.reshape(bsz, a_n, n_s)  # the log's step t
    now = track_rows.index_select(0, (agents.track_base + t[:, None]).reshape(-1)).reshape(bsz, a_n, 5)  # simulated
    v_t = lg[..., 1]
    u_prev_all = lg[..., 2]
    w_all = u_prev_all - agents.deficit * v_t  # simulated speed now (the log's where not simulated)
    hx_all, hy_all = torch.cos(now[..., 2]), torch.sin(now[..., 2])

    # ---- obstacles, field-major [13, B, A + 1]: (x, y, valid | logged x, y | vx, vy | heading cos |
    # logged vx, vy | heading sin | half length, width) — the agents at t (route speeds along the
    # simulated heading), the target (slot A) at t + 1. A simulated field and its logged one are
    # 3 rows apart, so a gathered field is a [2 (world), ...] view; x, y, valid lead for the search.
    t_xy, t_yaw, t_vel = target_next
    t_log = agents.target_log.gather(1, (t + 1).reshape(bsz, 1, 1).expand(bsz, 1, 4)).squeeze(1)  # [B, 4]
    half = agents.half_size
    tgt = torch.stack((t_xy[:, 0], t_xy[:, 1], torch.ones_like(t_yaw), t_log[:, 0], t_log[:, 1], t_vel[:, 0],
                       t_vel[:, 1], torch.cos(t_yaw), t_log[:, 2], t_log[:, 3], torch.sin(t_yaw), half[0, :, a_n],
                       half[1, :, a_n]))  # [13, B]
    obst = torch.cat((torch.stack((now[..., 0], now[..., 1], v_t, lg[..., 4], lg[..., 5], w_all * hx_all, w_all * hy_all,
                                   hx_all, u_prev_all * hx_all, u_prev_all * hy_all, hy_all, half[0, :, :a_n],
                                   half[1, :, :a_n])), tgt[..., None]), 2)
    n_o = obst.shape[0]
    obst_flat = obst.reshape(n_o, -1)  # column b·(A + 1) + o

    # Exact skip: an agent on its log whose surroundings are all on their logs sees identical
    # simulated and logged worlds (excess 0) and stays on its log. Only the target and lagging
    # agents deviate, so an agent needs the search when it lags, is near the target, or shares
    # its scene with a lagging agent.
    with torch.no_grad():
        lagging = agents.lag > 0
        # the target only matters as a candidate, i.e. within LOOKAHEAD in the simulated world
        # (the search's own distance; 1 m of margin for rounding)
        rel = (tgt[0:2, :, None] - obst[0:2, :, :a_n]).detach()  # [2, B, A]
        near = torch.addcmul(rel[0] * rel[0], rel[1], rel[1]) < (LOOKAHEAD + 1.0) ** 2
        needs = (lg[..., 0] > 0) & (lagging | near | lagging.any(1, keepdim=True))
    rows = needs.reshape(-1).nonzero().squeeze(1)  # [N] agent rows b·A + a
    n_r = rows.numel()
    if n_r == 0:
        return agents.replace(motion=torch.zeros_like(agents.motion))
    b_r = torch.div(rows, a_n, rounding_mode="floor")
    t_r = t.index_select(0, b_r)
    me = obst_flat.index_select(1, rows + b_r)  # [13, N]: each row's own obstacle entry
    lr = lg.reshape(-1, n_s).index_select(0, rows)  # [N, 13]: its log at t
    lag, d_prev = agents.motion.reshape(-1, 2).index_select(0, rows).unbind(-1)
    u_prev, u_now, s_log = lr[:, 2], lr[:, 3], lr[:, 6]
    w = u_prev - d_prev
    hx, hy, half_i = me[7], me[10], me[11:13]  # its simulated heading and half size
    k = min(NUM_CANDIDATES, a_n + 1)

    # ---- candidates: the nearest valid obstacles in front of each agent (no grad; their order
    # does not matter, the excess is a max over them)
    with torch.no_grad():
        o_xy = obst[0:3].detach().index_select(1, b_r)  # [3, N, A + 1] simulated x, y, valid
        dx, dy = o_xy[0] - me[0, :, None].detach(), o_xy[1] - me[1, :, None].detach()
        fwd = torch.addcmul(dx * hx[:, None].detach(), dy, hy[:, None].detach())
        ok = (o_xy[2] > 0) & agents.pair_ok.index_select(0, rows) & (fwd > -half_i[0, :, None].detach())
        score = torch.addcmul(dx * dx, dy, dy) + (~ok) * 1e30  # (an added penalty costs less than a where here)
        score, cand = score.topk(k, -1, largest=False, sorted=False)  # [N, K]
        cand_ok = score < LOOKAHEAD ** 2
    c = obst_flat.index_select(1, (b_r[:, None] * (a_n + 1) + cand).reshape(-1)).reshape(n_o, n_r, k)
    # world axis 0: 0 = simulated, 1 = logged (views of the field-major gather)
    cx, cy, cvx, cvy = c[0:4:3], c[1:5:3], c[5:9:3], c[6:10:3]  # [2, N, K]
    ego_s = torch.stack((s_log - lag, s_log))[..., None]  # [2, N, 1]
    ego_v = torch.stack((w, u_prev))[..., None]
    ego_x, ego_y = me[0:4:3, :, None], me[1:5:3, :, None]

    # ---- project onto the route near each candidate: its along-route distance is at least the
    # straight one, so the segments around arc length ``s + |Δ|`` (one before, two after) hold its
    # foot point on routes that bend less than ~90° between agent and obstacle
    node0 = rows * (t_len + 1)  # [N] column of route node 0
    arc = agents.route[0].view(-1, t_len + 1).index_select(0, rows)  # [N, T + 1]
    with torch.no_grad():
        rcx, rcy = cx.detach() - ego_x.detach(), cy.detach() - ego_y.detach()
        in_front = torch.addcmul(rcx * hx[:, None].detach(), rcy, hy[:, None].detach()) > 0
        dd = torch.addcmul(rcx * rcx, rcy, rcy).sqrt()  # [2, N, K]
        node = torch.searchsorted(arc, (ego_s.detach() + dd).transpose(0, 1).reshape(n_r, 2 * k))
        first = (node - 2).clamp(0, t_len - SEARCH_SEGMENTS).view(n_r, 2, k).transpose(0, 1)  # segments up to (T − 1, T)
        nidx = (first + node0[:, None])[None] + torch.arange(SEARCH_SEGMENTS, device=dev)[:, None, None, None]
    seg = agents.route[0:9].index_select(1, nidx.reshape(-1)).reshape(9, SEARCH_SEGMENTS, 2, n_r, k)
    ln, xn, yn, abl, abx, aby, inv = seg[0:7].unbind(0)  # [S, 2, N, K] each: start node and segment
    rx, ry = cx - xn, cy - yn
    tt = (torch.addcmul(rx * abx, ry, aby) * inv).clamp(0.0, 1.0)
    sig = torch.addcmul(ln, tt, abl)  # [S, 2, N, K] along-route position of each foot point
    with torch.no_grad():  # which segment: the nearest foot point (first of ties)
        ex_, ey_ = torch.addcmul(rx, tt, abx, value=-1), torch.addcmul(ry, tt, aby, value=-1)
        d2_all = torch.addcmul(ex_ * ex_, ey_, ey_)
        d2, pick = d2_all[0], torch.zeros_like(d2_all[0])  # (a float index: an int64 where costs more)
        for i in range(1, SEARCH_SEGMENTS):
            pick = torch.where(d2_all[i] < d2, float(i), pick)
            d2 = torch.minimum(d2, d2_all[i])
        pick = pick.long()
    # the chosen segment's foot point and unit direction (zero length: the agent's heading stands in)
    sig = sig.gather(0, pick[None]).squeeze(0)
    inv, ex, ey = seg[6:9].gather(1, pick[None, None].expand(3, 1, -1, -1, -1)).squeeze(1).unbind(0)
    deg = inv >= 1e12
    ex = torch.where(deg, hx[:, None], ex)
    ey = torch.where(deg, hy[:, None], ey)
    hxo, hyo = c[7], c[10]  # the simulated heading for both worlds
    cth = torch.addcmul(ex * hxo, ey, hyo).abs()
    sth = torch.addcmul(ex * hyo, ey, hxo, value=-1).abs()
    half_l, half_w = c[11], c[12]
    reach = torch.addcmul(torch.addcmul(half_i[1, :, None] + LATERAL_MARGIN, sth, half_l), cth, half_w)
    ahead = (d2 <= reach * reach) & in_front & (sig > ego_s) & cand_ok
    gap = torch.where(ahead, sig - ego_s - half_i[0, :, None] - torch.addcmul(cth * half_l, sth, half_w), torch.inf)
    v_lead = torch.addcmul(cvx * ex, cvy, ey)
    inter = idm.interaction(gap, idm.desired_gap(ego_v, v_lead, params.a, params.b, params.s0, params.thw))
    excess = (inter[0] - inter[1]).clamp_min(0.0).amax(-1)  # [N]

    # ---- speed and progress
    recover = params.a * idm.free_term(w, u_prev, params.delta).clamp_min(0.0)
    d_new = (d_prev + dt * (params.a * excess - recover)).clamp_min(0.0)
    w_new = torch.maximum(u_now - d_new, torch.minimum(u_now, w - idm.MAX_DECEL * dt)).clamp_min(0.0)
    d_new = u_now - w_new
    lag_new = lag + d_new * dt

    # ---- pose at t + 1 on the route: between the last node at or before it and the next
    s_new = lr[:, 7] - lag_new
    mm = torch.searchsorted(arc, s_new[:, None].contiguous(), right=True).squeeze(1) - 1  # [N]
    mm = torch.minimum(mm.clamp_min(0), t_r)
    p = agents.route.index_select(1, node0 + mm)  # [12, N]: the node and its segment
    frac = ((s_new - p[0]) / p[10]).clamp(0.0, 1.0)
    xy_r = torch.addcmul(p[1:3], frac, p[4:6])
    yaw_r = _wrap(torch.addcmul(p[9:10], frac, p[11:12]))
    logged = lr[:, 8:13].t()  # (x, y, yaw, vx, vy) at t + 1
    pose = torch.where(lag_new <= 0, logged[0:3], torch.cat((xy_r, yaw_r)))  # [3, N]
    # the logged velocity less the speed deficit along the heading (the log's exactly when D = 0)
    vel = logged[3:5] - d_new * torch.cat((torch.cos(pose[2:3]), torch.sin(pose[2:3])))
    new = torch.cat((pose, vel)).t().to(agents.track.dtype)
    track = track_rows.index_copy(0, rows * t_len + t_r + 1, new)
    motion = agents.motion.new_zeros(bsz * a_n, 2).index_copy(0, rows, torch.stack((lag_new, d_new), -1))
    return agents.replace(track=track.reshape(agents.track.shape), motion=motion.reshape(bsz, a_n, 2))
