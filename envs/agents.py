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
NUM_CANDIDATES = 6  # nearest obstacles in front considered per agent
SEARCH_SEGMENTS = 3  # route segments searched per candidate
LATERAL_MARGIN = 0.2  # m: extra lateral reach of the agent's swept box along its route


@dataclass(frozen=True)
class AgentSim:
    """The simulated surrounding agents of a batch ``[B, A]`` (T = the log's steps).

    Attributes:
        xy: [B, A, T, 2] simulated tracks (the log where not simulated or replayed); yaw: [B, A, T];
            vel: [B, A, T, 2] (the logged velocity where an agent is on its log, else speed × heading).
        lag: [B, A] metres behind the logged arc length at the state's time step.
        deficit: [B, A] m/s below the logged speed over the last step.
        route_xy: [B, A, T + 1, 2] route nodes (last: the end of the straight extension);
            route_s: [B, A, T + 1] their cumulative arc length; route_yaw: [B, A, T] logged heading.
        log_speed: [B, A, T] ``u_t`` over ``(t, t+1]`` (0 at the last step).
        reactive: [B, A] bool: the agent may react (non-target vehicle with a valid step).
    """

    xy: Tensor
    yaw: Tensor
    vel: Tensor
    lag: Tensor
    deficit: Tensor
    route_xy: Tensor
    route_s: Tensor
    route_yaw: Tensor
    log_speed: Tensor
    reactive: Tensor

    def replace(self, **changes) -> AgentSim:
        return dataclasses.replace(self, **changes)

    def detach(self) -> AgentSim:
        return self.replace(xy=self.xy.detach(), yaw=self.yaw.detach(), vel=self.vel.detach(),
                            lag=self.lag.detach(), deficit=self.deficit.detach())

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
    """Routes and on-log states of a batched scenario's agents (the ``reset`` of reactive agents)."""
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
    reactive[torch.arange(bsz, device=dev), scenario.target] = False
    zeros = xy.new_zeros(bsz, a)
    return AgentSim(xy=xy.clone(), yaw=yaw.clone(), vel=scenario.vel.clone(), lag=zeros, deficit=zeros.clone(),
                    route_xy=route_xy, route_s=route_s, route_yaw=r_yaw, log_speed=log_speed, reactive=reactive)


def with_agents(scenario: Scenario, agents: AgentSim | None) -> Scenario:
    """The scenario as the simulation sees it: agents' tracks replaced by the simulated ones."""
    if agents is None:
        return scenario
    out = copy.copy(scenario)  # same shapes and dtypes as the validated log: skip re-validation
    for name in ("xy", "yaw", "vel"):
        object.__setattr__(out, name, getattr(agents, name))
    return out


def reactive_step(agents: AgentSim, scenario: Scenario, t: Tensor, target_next: tuple[Tensor, Tensor, Tensor],
                  target_log_next: tuple[Tensor, Tensor], params: idm.IDMParams = idm.REACTIVE) -> AgentSim:
    """Advance every reactive agent from step ``t [B]`` to ``t + 1``.

    Args:
        agents: the agents' state at ``t``.
        scenario: the batched logs.
        t: [B] int64 current step (``t + 1 < T``).
        target_next: the simulated target at ``t + 1``: ``(xy [B, 2], yaw [B], vel [B, 2])``.
        target_log_next: the logged target at ``t + 1``: ``(xy [B, 2], vel [B, 2])``, velocities
            in the same convention as ``target_next``'s (a backward difference).
    """
    dt = scenario.dt
    valid = scenario.valid
    bsz, a_n, t_len = valid.shape
    dev, dtype = agents.xy.device, agents.xy.dtype
    ar_b = torch.arange(bsz, device=dev)
    t1 = t + 1
    v_t, v_t1 = _at(valid, t), _at(valid, t1)
    v_prev = _at(valid, (t - 1).clamp_min(0)) & (t >= 1)[:, None]
    active = agents.reactive & v_t & v_t1  # [B, A]
    u_now = _at(agents.log_speed, t)
    u_prev = torch.where(v_prev, _at(agents.log_speed, (t - 1).clamp_min(0)), u_now)
    lag = torch.where(v_t, agents.lag, torch.zeros_like(agents.lag))
    deficit = torch.where(v_t, agents.deficit, torch.zeros_like(agents.deficit))
    w = u_prev - deficit  # simulated speed now
    s_log = _at(agents.route_s, t)  # logged arc length now
    s_sim = s_log - lag

    # ---- obstacles [B, A + 1]: the agents at t (simulated / logged), the target at t + 1
    p_sim = _at(agents.xy, t)
    yaw_sim = _at(agents.yaw, t)
    p_log = _at(scenario.xy, t)
    o_xy = torch.cat((p_sim, target_next[0][:, None]), 1)
    o_xy_log = torch.cat((p_log, target_log_next[0][:, None]), 1)
    o_yaw = torch.cat((yaw_sim, target_next[1][:, None]), 1)
    head_sim = torch.stack((torch.cos(yaw_sim), torch.sin(yaw_sim)), -1)
    # agents' velocities as route speeds (simulated w, logged u) along the simulated heading
    o_vel = torch.cat((w[..., None] * head_sim, target_next[2][:, None]), 1)
    o_vel_log = torch.cat((u_prev[..., None] * head_sim, target_log_next[1][:, None]), 1)
    o_size = torch.cat((scenario.size, scenario.size[ar_b, scenario.target][:, None]), 1)
    o_ok = torch.cat((v_t, torch.ones(bsz, 1, dtype=torch.bool, device=dev)), 1)
    o_ok[ar_b, scenario.target] = False  # the target's logged row: the simulated target stands in
    n_o = a_n + 1
    s_nodes = agents.route_s[:, :, :t_len].contiguous()

    # ---- candidates: the nearest valid obstacles in front of each agent (no grad)
    with torch.no_grad():
        rel = o_xy.detach()[:, None] - p_sim.detach()[:, :, None]  # [B, A, A + 1, 2]
        fwd = (rel * head_sim.detach()[:, :, None]).sum(-1)
        d2 = (rel * rel).sum(-1)
        ok = o_ok[:, None] & (fwd > -scenario.size[..., 0:1] / 2) & (d2 < LOOKAHEAD ** 2)
        ok = ok & ~torch.eye(a_n, n_o, dtype=torch.bool, device=dev)[None]
        k = min(NUM_CANDIDATES, n_o)
        score, cand = torch.where(ok, d2, torch.inf).topk(k, -1, largest=False)  # [B, A, K]
        cand_ok = torch.isfinite(score) & active[..., None]

    def pick(x: Tensor) -> Tensor:  # [B, A + 1, ...] -> [B, A, K, ...]
        idx = cand.reshape(bsz, a_n * k, *([1] * (x.dim() - 2))).expand(bsz, a_n * k, *x.shape[2:])
        return x.gather(1, idx).reshape(bsz, a_n, k, *x.shape[2:])

    c_xy = torch.cat((pick(o_xy), pick(o_xy_log)), 2)  # [B, A, 2K, 2]: simulated, then logged
    c_vel = torch.cat((pick(o_vel), pick(o_vel_log)), 2)
    c_yaw = pick(o_yaw).repeat(1, 1, 2)  # the simulated heading for both (same extents)
    c_size = pick(o_size).repeat(1, 1, 2, 1)
    ego_s = torch.cat((s_sim[..., None].expand(-1, -1, k), s_log[..., None].expand(-1, -1, k)), -1)
    ego_v = torch.cat((w[..., None].expand(-1, -1, k), u_prev[..., None].expand(-1, -1, k)), -1)

    # ---- project onto the route near each candidate: its along-route distance is at least the
    # straight one, so the segments around arc length ``s + |Δ|`` (one before, two after) hold its
    # foot point on routes that bend less than ~90° between agent and obstacle
    with torch.no_grad():
        ego_xy = torch.stack((p_sim, p_log), 2)[:, :, :, None].expand(-1, -1, -1, k, -1)
        rel_c = c_xy.detach() - ego_xy.reshape(bsz, a_n, 2 * k, 2).detach()
        dd = torch.linalg.vector_norm(rel_c, dim=-1)
        in_front = (rel_c * head_sim.detach()[:, :, None]).sum(-1) > 0  # centre ahead of the agent's
        node = torch.searchsorted(agents.route_s.reshape(bsz * a_n, -1),
                                  (ego_s.detach() + dd).reshape(bsz * a_n, -1)).reshape(bsz, a_n, 2 * k)
        first = (node - 2).clamp(0, t_len - SEARCH_SEGMENTS)  # segments up to (T − 1, T)
    cx, cy = c_xy[..., 0], c_xy[..., 1]
    best_d2 = best_sigma = best_ex = best_ey = None
    for j in range(SEARCH_SEGMENTS):  # a few segments per candidate, no loop over agents
        n0 = first + j
        ax_, ay_ = agents.route_xy[..., 0].gather(2, n0), agents.route_xy[..., 1].gather(2, n0)
        bx_, by_ = agents.route_xy[..., 0].gather(2, n0 + 1), agents.route_xy[..., 1].gather(2, n0 + 1)
        s0_ = agents.route_s.gather(2, n0)
        abx, aby = bx_ - ax_, by_ - ay_
        len2 = abx * abx + aby * aby
        inv = 1.0 / len2.clamp_min(1e-12)
        rx, ry = cx - ax_, cy - ay_
        tt = ((rx * abx + ry * aby) * inv).clamp(0.0, 1.0)
        ox, oy = rx - tt * abx, ry - tt * aby
        d2 = ox * ox + oy * oy
        seg_len = agents.route_s.gather(2, n0 + 1) - s0_
        sig = s0_ + tt * seg_len
        deg = len2 <= 1e-12
        inv_len = inv.sqrt()
        ex = torch.where(deg, head_sim[..., 0:1], abx * inv_len)
        ey = torch.where(deg, head_sim[..., 1:2], aby * inv_len)
        if best_d2 is None:
            best_d2, best_sigma, best_ex, best_ey = d2, sig, ex, ey
        else:
            better = d2 < best_d2
            best_d2 = torch.where(better, d2, best_d2)
            best_sigma = torch.where(better, sig, best_sigma)
            best_ex = torch.where(better, ex, best_ex)
            best_ey = torch.where(better, ey, best_ey)
    hx, hy = torch.cos(c_yaw), torch.sin(c_yaw)
    cth = (best_ex * hx + best_ey * hy).abs()
    sth = (best_ex * hy - best_ey * hx).abs()
    long_ext = cth * c_size[..., 0] / 2 + sth * c_size[..., 1] / 2
    lat_ext = sth * c_size[..., 0] / 2 + cth * c_size[..., 1] / 2
    reach = scenario.size[..., 1:2] / 2 + lat_ext + LATERAL_MARGIN
    on_route = best_d2 <= reach * reach
    ahead = on_route & in_front & (best_sigma > ego_s) & cand_ok.repeat(1, 1, 2)
    gap = torch.where(ahead, best_sigma - ego_s - scenario.size[..., 0:1] / 2 - long_ext, torch.inf)
    v_lead = c_vel[..., 0] * best_ex + c_vel[..., 1] * best_ey
    s_star = idm.desired_gap(ego_v, v_lead, params.a, params.b, params.s0, params.thw)
    inter = idm.interaction(gap, s_star)
    excess = (inter[..., :k] - inter[..., k:]).clamp_min(0.0).amax(-1)  # [B, A]

    # ---- speed and progress
    recover = params.a * idm.free_term(w, u_prev, params.delta).clamp_min(0.0)
    d_new = (deficit + dt * (params.a * excess - recover)).clamp_min(0.0)
    w_new = u_now - d_new
    w_new = torch.maximum(w_new, torch.minimum(u_now, w - idm.MAX_DECEL * dt)).clamp_min(0.0)
    d_new = torch.where(active, u_now - w_new, torch.zeros_like(w_new))
    lag_new = torch.where(active, lag + d_new * dt, torch.zeros_like(lag))

    # ---- pose at t + 1 on the route
    s_new = _at(agents.route_s, t1) - lag_new
    mm = torch.searchsorted(s_nodes, s_new[..., None].contiguous(), right=True).squeeze(-1) - 1
    mm = torch.minimum(mm.clamp_min(0), t[:, None].expand(-1, a_n))  # the last node <= s_new up to t
    s_m = s_nodes.gather(2, mm[..., None]).squeeze(-1)
    s_m1 = s_nodes.gather(2, (mm + 1)[..., None]).squeeze(-1)
    frac = ((s_new - s_m) / (s_m1 - s_m).clamp_min(1e-9)).clamp(0.0, 1.0)
    r0 = agents.route_xy.gather(2, mm[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
    r1 = agents.route_xy.gather(2, (mm + 1)[..., None, None].expand(-1, -1, 1, 2)).squeeze(2)
    y0 = agents.route_yaw.gather(2, mm[..., None]).squeeze(-1)
    y1 = agents.route_yaw.gather(2, (mm + 1)[..., None]).squeeze(-1)
    on_log = lag_new <= 0
    xy_new = torch.where(on_log[..., None], _at(scenario.xy, t1), r0 + frac[..., None] * (r1 - r0))
    yaw_new = torch.where(on_log, _at(scenario.yaw, t1), _wrap(y0 + frac * _wrap(y1 - y0)))
    # the logged velocity less the speed deficit along the heading (the log's exactly when D = 0)
    vel_new = _at(scenario.vel, t1) - d_new[..., None] * torch.stack((torch.cos(yaw_new), torch.sin(yaw_new)), -1)

    tidx = t1.reshape(bsz, 1, 1).expand(bsz, a_n, 1)
    return agents.replace(
        xy=agents.xy.scatter(2, tidx[..., None].expand(-1, -1, -1, 2), xy_new[:, :, None].to(dtype)),
        yaw=agents.yaw.scatter(2, tidx, yaw_new[:, :, None].to(dtype)),
        vel=agents.vel.scatter(2, tidx[..., None].expand(-1, -1, -1, 2), vel_new[:, :, None].to(dtype)),
        lag=lag_new, deficit=d_new)
