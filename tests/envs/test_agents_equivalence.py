"""The batched reactive step against the implementation it replaced (an oracle kept here only).

``old_init_agents`` / ``old_reactive_step`` below are the reactive agents as first built (commit
ae8876c): per-step routes, a where-chain over segments, one gather per quantity. The current
:func:`rectify.envs.agents.reactive_step` lays the log out once per episode and gathers whole rows;
it must compute the same function: the same tracks, lags and deficits (to float rounding) and the
same gradients, on random states (random lags, deficits, perturbed poses, a target off its log)
and along rollouts in which agents brake.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import pytest
import torch
from factories import make_scenario
from reactive_scenes import follower_scene
from rectify import idm
from rectify.envs import agents as ag
from rectify.scenarios.schema import AgentKind, Scenario

Tensor = torch.Tensor
ROUTE_EXTENSION, LOOKAHEAD, NUM_CANDIDATES, SEARCH_SEGMENTS, LATERAL_MARGIN = (
    ag.ROUTE_EXTENSION, ag.LOOKAHEAD, ag.NUM_CANDIDATES, ag.SEARCH_SEGMENTS, ag.LATERAL_MARGIN)
ATOL = 1e-4  # m, m/s, rad: float32 rounding of a reordered sum, over a few steps


# ----------------------------------------------------------------------------------- the oracle
@dataclass(frozen=True)
class OldAgentSim:
    """The agents' state as the oracle keeps it (T = the log's steps).

    Attributes:
        track: [B, A, T, 5] simulated ``(x, y, yaw, vx, vy)`` (the log where not simulated or
            replayed; the velocity is the logged one less the speed deficit along the heading);
            :attr:`xy`, :attr:`yaw`, :attr:`vel` are views of it.
        lag: [B, A] metres behind the logged arc length at the state's time step.
        deficit: [B, A] m/s below the logged speed over the last step.
        route: [B, A, T + 1, 3] route nodes ``(x, y, arc length)`` (the last: the end of the
            straight extension); :attr:`route_xy`, :attr:`route_s` are views of it.
        arc: [B, A, T + 1] the route's arc lengths again, contiguous (the searches' boundaries).
        log: [B, A, T, 8] per step ``(valid, u_t, L_t, x, y, yaw, vx, vy)`` of the log: ``u_t`` the
            logged speed over ``(t, t+1]`` (0 at the last step), ``L_t`` the logged arc length,
            the pose the route's (invalid steps filled).
        reactive: [B, A] bool: the agent may react (non-target vehicle with a valid step).
    """

    track: Tensor
    lag: Tensor
    deficit: Tensor
    route: Tensor
    arc: Tensor
    log: Tensor
    reactive: Tensor

    xy = property(lambda self: self.track[..., 0:2])
    yaw = property(lambda self: self.track[..., 2])
    vel = property(lambda self: self.track[..., 3:5])
    route_xy = property(lambda self: self.route[..., 0:2])
    route_s = property(lambda self: self.route[..., 2])
    log_speed = property(lambda self: self.log[..., 1])

    def replace(self, **changes) -> OldAgentSim:
        return dataclasses.replace(self, **changes)

    def detach(self) -> OldAgentSim:
        return self.replace(track=self.track.detach(), lag=self.lag.detach(), deficit=self.deficit.detach())



def _wrap(a: Tensor) -> Tensor:
    return torch.remainder(a + math.pi, 2 * math.pi) - math.pi


def old_init_agents(scenario: Scenario) -> OldAgentSim:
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
    log = torch.cat((valid[..., None].to(xy.dtype), log_speed[..., None], route_s[:, :, :t_len, None],
                     route_xy[:, :, :t_len], r_yaw[..., None], scenario.vel), -1)
    track = torch.cat((xy, yaw[..., None], scenario.vel), -1)
    return OldAgentSim(track=track, lag=zeros, deficit=zeros.clone(),
                    route=torch.cat((route_xy, route_s[..., None]), -1).contiguous(), arc=route_s.contiguous(), log=log,
                    reactive=reactive)


def old_reactive_step(agents: OldAgentSim, scenario: Scenario, t: Tensor, target_next: tuple[Tensor, Tensor, Tensor],
                  target_log_next: tuple[Tensor, Tensor], params: idm.IDMParams = idm.REACTIVE) -> OldAgentSim:
    """Advance every reactive agent from step ``t [B]`` to ``t + 1``.

    The agents that can move this step (reactive, valid at ``t`` and ``t + 1``) and can see a
    deviation (they lag, are within ``LOOKAHEAD + 20`` m of the target, or share the scene with a
    lagging agent) are gathered into rows ``[N]`` first (one ``nonzero``): pedestrians, static
    objects, padding and undisturbed traffic cost nothing, exactly (they stay on their logs).

    Args:
        agents: the agents' state at ``t``.
        scenario: the batched logs.
        t: [B] int64 current step (``t + 1 < T``).
        target_next: the simulated target at ``t + 1``: ``(xy [B, 2], yaw [B], vel [B, 2])``.
        target_log_next: the logged target at ``t + 1``: ``(xy [B, 2], vel [B, 2])``, velocities
            in the same convention as ``target_next``'s (a backward difference).
    """
    dt = scenario.dt
    bsz, a_n, t_len = scenario.valid.shape
    dev = agents.track.device
    n_f = agents.log.shape[-1]
    t1 = t + 1
    t3 = torch.stack(((t - 1).clamp_min(0), t, t1), 1)  # [B, 3]
    # row gathers from flat tables (index_select of whole rows: far cheaper than gather)
    base = torch.arange(bsz * a_n, device=dev).reshape(bsz, a_n, 1)  # agent rows
    log_rows = agents.log.reshape(-1, n_f)
    g = log_rows.index_select(0, (base * t_len + t3[:, None]).reshape(-1)).reshape(bsz, a_n, 3, n_f)  # t−1, t, t+1
    track_rows = agents.track.reshape(-1, 5)
    now = track_rows.index_select(0, (base[..., 0] * t_len + t[:, None]).reshape(-1)).reshape(bsz, a_n, 5)
    v_t, v_t1 = g[:, :, 1, 0] > 0, g[:, :, 2, 0] > 0
    v_prev = (g[:, :, 0, 0] > 0) & (t >= 1)[:, None]
    active = agents.reactive & v_t & v_t1  # [B, A]
    u_prev_all = torch.where(v_prev, g[:, :, 0, 1], g[:, :, 1, 1])
    w_all = u_prev_all - agents.deficit * v_t  # simulated speed now (the log's where not simulated)
    hx_all, hy_all = torch.cos(now[..., 2]), torch.sin(now[..., 2])
    head = torch.stack((hx_all, hy_all), -1)

    # ---- obstacles [B, A + 1, 11]: (x, y | logged x, y | yaw | v | logged v | length, width); the
    # agents at t (route speeds along the simulated heading), the target at t + 1
    size_t = scenario.size[torch.arange(bsz, device=dev), scenario.target]
    obst = torch.cat((
        torch.cat((now[..., 0:2], g[:, :, 1, 3:5], now[..., 2:3], w_all[..., None] * head,
                   u_prev_all[..., None] * head, scenario.size), -1),
        torch.cat((target_next[0], target_log_next[0], target_next[1][:, None], target_next[2], target_log_next[1],
                   size_t), -1)[:, None]), 1)
    o_ok = torch.cat((v_t, torch.ones(bsz, 1, dtype=torch.bool, device=dev)), 1)
    o_ok = o_ok & ~torch.nn.functional.one_hot(scenario.target, a_n + 1).bool()  # the simulated target stands in

    zeros = agents.lag.new_zeros(bsz * a_n)
    # Exact skip: an agent on its log whose surroundings are all on their logs sees identical
    # simulated and logged worlds (excess 0) and stays on its log. Only the target and lagging
    # agents deviate, so an agent needs the search when it lags, is near the target, or shares
    # its scene with a lagging agent.
    with torch.no_grad():
        lagging = agents.lag > 0
        near = ((now[..., 0:2] - target_next[0][:, None]).detach().square().sum(-1) < (LOOKAHEAD + 20.0) ** 2) \
            | ((g[:, :, 1, 3:5] - target_log_next[0][:, None]).square().sum(-1) < (LOOKAHEAD + 20.0) ** 2)
        needs = active & (lagging | near | lagging.any(1, keepdim=True))
    rows = needs.reshape(-1).nonzero().squeeze(1)  # [N] agent rows b·A + a
    n_r = rows.numel()
    if n_r == 0:
        return agents.replace(lag=zeros.reshape(bsz, a_n), deficit=zeros.reshape(bsz, a_n))
    b_r = rows // a_n
    a_r = rows - b_r * a_n
    t_r = t.index_select(0, b_r)

    def row(x: Tensor) -> Tensor:  # [B, A, ...] -> [N, ...]
        return x.reshape(bsz * a_n, *x.shape[2:]).index_select(0, rows)

    lag, d_prev = row(agents.lag), row(agents.deficit)
    u_prev, w = row(u_prev_all), row(w_all)
    gr = row(g)  # [N, 3, 8]
    u_now, s_log = gr[:, 1, 1], gr[:, 1, 2]
    s_sim = s_log - lag
    nr = row(now)
    hx, hy = row(hx_all), row(hy_all)
    size_i = row(scenario.size)  # [N, 2]
    k = min(NUM_CANDIDATES, a_n + 1)

    # ---- candidates: the nearest valid obstacles in front of each agent (no grad)
    with torch.no_grad():
        o_xy = obst[..., 0:2].detach().index_select(0, b_r)  # [N, A + 1, 2]
        dx, dy = o_xy[..., 0] - nr[:, 0:1].detach(), o_xy[..., 1] - nr[:, 1:2].detach()
        fwd = dx * hx[:, None].detach() + dy * hy[:, None].detach()
        ok = o_ok.index_select(0, b_r) & (fwd > -size_i[:, 0:1] / 2) \
            & (torch.arange(a_n + 1, device=dev) != a_r[:, None])
        score = torch.where(ok, dx * dx + dy * dy, torch.inf)
        score, cand = score.topk(k, -1, largest=False)  # [N, K]
        cand_ok = score < LOOKAHEAD ** 2
    c = obst.reshape(-1, obst.shape[-1]).index_select(0, (b_r[:, None] * (a_n + 1) + cand).reshape(-1))
    c = c.reshape(n_r, k, -1)
    # world axis 1: 0 = simulated, 1 = logged
    c_xy = torch.stack((c[..., 0:2], c[..., 2:4]), 1)  # [N, 2, K, 2]
    c_v = torch.stack((c[..., 5:7], c[..., 7:9]), 1)
    ego_s = torch.stack((s_sim, s_log), -1)[..., None]  # [N, 2, 1]
    ego_v = torch.stack((w, u_prev), -1)[..., None]

    # ---- project onto the route near each candidate: its along-route distance is at least the
    # straight one, so the segments around arc length ``s + |Δ|`` (one before, two after) hold its
    # foot point on routes that bend less than ~90° between agent and obstacle
    ego_xy = torch.stack((nr[:, 0:2], gr[:, 1, 3:5]), 1)[:, :, None]  # [N, 2, 1, 2]
    with torch.no_grad():
        rel_c = c_xy.detach() - ego_xy.detach()
        in_front = (rel_c[..., 0] * hx[:, None, None] + rel_c[..., 1] * hy[:, None, None]) > 0
        dd = torch.linalg.vector_norm(rel_c, dim=-1)  # [N, 2, K]
        arc = agents.arc.reshape(bsz * a_n, -1).index_select(0, rows)  # [N, T + 1]
        node = torch.searchsorted(arc, (ego_s.detach() + dd).reshape(n_r, 2 * k))
        first = (node - 2).clamp(0, t_len - SEARCH_SEGMENTS)  # segments up to (T − 1, T)
        nidx = (first + rows[:, None] * (t_len + 1))[..., None] + torch.arange(SEARCH_SEGMENTS + 1, device=dev)
    nodes = agents.route.reshape(-1, 3).index_select(0, nidx.reshape(-1)).reshape(n_r, 2, k, SEARCH_SEGMENTS + 1, 3)
    seg_a = nodes[..., :-1, :]
    ab = nodes[..., 1:, :] - seg_a  # [N, 2, K, S, 3]: (dx, dy, arc length)
    abx, aby = ab[..., 0], ab[..., 1]
    len2 = abx * abx + aby * aby
    inv = 1.0 / len2.clamp_min(1e-12)
    rx = c_xy[..., 0:1] - seg_a[..., 0]
    ry = c_xy[..., 1:2] - seg_a[..., 1]
    tt = ((rx * abx + ry * aby) * inv).clamp(0.0, 1.0)
    ex_, ey_ = rx - tt * abx, ry - tt * aby
    d2 = ex_ * ex_ + ey_ * ey_
    sig = seg_a[..., 2] + tt * ab[..., 2]
    # the segment nearest the candidate (first of ties): a where-chain over the few segments
    q = [d2[..., 0], sig[..., 0], abx[..., 0], aby[..., 0], inv[..., 0]]
    for i in range(1, SEARCH_SEGMENTS):
        better = d2[..., i].detach() < q[0].detach()
        q = [torch.where(better, x[..., i], y) for x, y in zip((d2, sig, abx, aby, inv), q)]
    d2, sig = q[0], q[1]
    deg = q[4] >= 1e12  # a zero-length segment: the agent's heading stands in
    il = q[4].sqrt()
    ex = torch.where(deg, hx[:, None, None], q[2] * il)
    ey = torch.where(deg, hy[:, None, None], q[3] * il)
    yaw_o = c[..., 4][:, None]  # the simulated heading for both worlds (same extents)
    hxo, hyo = torch.cos(yaw_o), torch.sin(yaw_o)
    cth = (ex * hxo + ey * hyo).abs()
    sth = (ex * hyo - ey * hxo).abs()
    half_l, half_w = c[..., 9][:, None] / 2, c[..., 10][:, None] / 2
    reach = size_i[:, 1, None, None] / 2 + sth * half_l + cth * half_w + LATERAL_MARGIN
    ahead = (d2 <= reach * reach) & in_front & (sig > ego_s) & cand_ok[:, None]
    gap = torch.where(ahead, sig - ego_s - size_i[:, 0, None, None] / 2 - (cth * half_l + sth * half_w), torch.inf)
    v_lead = c_v[..., 0] * ex + c_v[..., 1] * ey
    inter = idm.interaction(gap, idm.desired_gap(ego_v, v_lead, params.a, params.b, params.s0, params.thw))
    excess = (inter[:, 0] - inter[:, 1]).clamp_min(0.0).amax(-1)  # [N]

    # ---- speed and progress
    recover = params.a * idm.free_term(w, u_prev, params.delta).clamp_min(0.0)
    d_new = (d_prev + dt * (params.a * excess - recover)).clamp_min(0.0)
    w_new = torch.maximum(u_now - d_new, torch.minimum(u_now, w - idm.MAX_DECEL * dt)).clamp_min(0.0)
    d_new = u_now - w_new
    lag_new = lag + d_new * dt

    # ---- pose at t + 1 on the route: between the last node at or before it and the next
    s_new = gr[:, 2, 2] - lag_new
    mm = torch.searchsorted(arc, s_new[:, None].contiguous(), right=True).squeeze(1) - 1  # [N]
    mm = torch.minimum(mm.clamp_min(0), t_r)
    r0 = rows * t_len + mm
    p0, p1 = log_rows.index_select(0, r0), log_rows.index_select(0, r0 + 1)
    frac = ((s_new - p0[:, 2]) / (p1[:, 2] - p0[:, 2]).clamp_min(1e-9)).clamp(0.0, 1.0)[:, None]
    xy_r = p0[:, 3:5] + frac * (p1[:, 3:5] - p0[:, 3:5])
    yaw_r = _wrap(p0[:, 5:6] + frac * _wrap(p1[:, 5:6] - p0[:, 5:6]))
    on_log = (lag_new <= 0)[:, None]
    logged = gr[:, 2, 3:8]  # (x, y, yaw, vx, vy) at t + 1
    pose = torch.where(on_log, logged[:, 0:3], torch.cat((xy_r, yaw_r), -1))
    # the logged velocity less the speed deficit along the heading (the log's exactly when D = 0)
    vel = logged[:, 3:5] - d_new[:, None] * torch.cat((torch.cos(pose[:, 2:3]), torch.sin(pose[:, 2:3])), -1)
    new = torch.cat((pose, vel), -1).to(agents.track.dtype)
    track = track_rows.index_copy(0, rows * t_len + t_r + 1, new).reshape(agents.track.shape)
    return agents.replace(track=track, lag=zeros.index_copy(0, rows, lag_new).reshape(bsz, a_n),
                          deficit=zeros.index_copy(0, rows, d_new).reshape(bsz, a_n))


# ----------------------------------------------------------------------------------- tests
def _scenes() -> list[Scenario]:
    from rectify.scenarios.sources.synthetic import SyntheticConfig, generate_scenario

    out = [generate_scenario(SyntheticConfig(), i) for i in range(6)]
    out += [make_scenario(num_agents=32, num_lanes=4, T=17), make_scenario(num_agents=9, num_lanes=3, invalid_tail=5, T=17)]
    out += [follower_scene(gap=3.0, speed=8.0, T=17), follower_scene(gap=2.0, speed=12.0, lane_y=3.5, T=17)]
    t_min = min(s.num_steps for s in out)
    a_max = max(s.num_agents for s in out)
    return [_fit(s, t_min, a_max) for s in out]


def _fit(sc: Scenario, t_len: int, a_max: int) -> Scenario:
    """The same scene over ``t_len`` steps and ``a_max`` agent slots (invalid padding): one batch."""
    arrays = {"xy": sc.xy[:, :t_len], "yaw": sc.yaw[:, :t_len], "vel": sc.vel[:, :t_len], "valid": sc.valid[:, :t_len]}
    pad = a_max - sc.num_agents
    if pad:
        arrays = {k: torch.cat((v, v.new_zeros(pad, *v.shape[1:])), 0) for k, v in arrays.items()}
        arrays["size"] = torch.cat((sc.size, sc.size.new_ones(pad, 2)), 0)
        arrays["kind"] = torch.cat((sc.kind, sc.kind.new_full((pad,), int(AgentKind.VEHICLE))), 0)
    return sc.replace(current=torch.as_tensor(min(int(sc.current), t_len - 2)), **arrays)


def _pair(batch: Scenario, seed: int):
    """The old and the new state of the same random agents: lags, deficits, poses off the log."""
    g = torch.Generator().manual_seed(seed)
    old, new = old_init_agents(batch), ag.init_agents(batch)
    bsz, a_n, t_len = batch.valid.shape
    react = old.reactive.float()
    some = (torch.rand(bsz, a_n, generator=g) < 0.6).float() * react
    lag = some * torch.rand(bsz, a_n, generator=g) * 6.0
    deficit = some * torch.rand(bsz, a_n, generator=g) * 3.0
    track = old.track + torch.randn(old.track.shape, generator=g) * 0.3 * some[..., None, None]
    return (old.replace(track=track, lag=lag, deficit=deficit),
            new.replace(track=track, motion=torch.stack((lag, deficit), -1)))


def _target_next(batch: Scenario, t: Tensor, g: torch.Generator, scale: float):
    """A target near its log at ``t + 1`` (position, heading, backward-difference velocity)."""
    xy, yaw = batch.target_track()
    ar = torch.arange(len(batch))
    nxt = xy[ar, t + 1] + torch.randn(len(batch), 2, generator=g) * scale
    log_next, log_now = xy[ar, t + 1], xy[ar, t]
    return (nxt, yaw[ar, t + 1] + 0.2 * scale * torch.randn(len(batch), generator=g), (nxt - xy[ar, t]) / batch.dt), \
        (log_next, (log_next - log_now) / batch.dt)


def _assert_same(old: OldAgentSim, new: ag.AgentSim) -> None:
    torch.testing.assert_close(new.track, old.track, atol=ATOL, rtol=0)
    torch.testing.assert_close(new.lag, old.lag, atol=ATOL, rtol=0)
    torch.testing.assert_close(new.deficit, old.deficit, atol=ATOL, rtol=0)


def test_init_lays_out_the_same_routes_and_logs():
    batch = Scenario.stack(_scenes())
    old, new = old_init_agents(batch), ag.init_agents(batch)
    assert torch.equal(new.route_xy, old.route_xy) and torch.equal(new.route_s, old.route_s)
    assert torch.equal(new.log_speed, old.log_speed) and torch.equal(new.arc, old.arc)
    assert torch.equal(new.reactive, old.reactive)
    steps = new.steps.transpose(1, 2)  # [B, A, T, 13]
    assert torch.equal(steps[..., 4:7], old.log[..., 2:5].roll(-1, -1))  # x, y, L at t
    assert torch.equal(steps[:, :, :-1, 8:13], old.log[:, :, 1:, 3:8])  # the pose at t + 1
    moves = old.reactive[..., None] & (old.log[..., 0] > 0) & (old.log[..., 0] > 0).roll(-1, -1)
    assert torch.equal(steps[:, :, :-1, 0] > 0, moves[:, :, :-1])


@pytest.mark.parametrize("seed", range(6))
@pytest.mark.parametrize("scale", [0.0, 0.5, 4.0])
def test_one_step_from_random_states_matches_the_oracle(seed, scale):
    batch = Scenario.stack(_scenes())
    old, new = _pair(batch, seed)
    g = torch.Generator().manual_seed(100 + seed)
    t = torch.randint(0, batch.num_steps - 1, (len(batch),), generator=g)
    target_next, target_log_next = _target_next(batch, t, g, scale)
    old1 = old_reactive_step(old, batch, t, target_next, target_log_next)
    new1 = ag.reactive_step(new, batch, t, target_next)
    _assert_same(old1, new1)
    assert float(old1.lag.max()) > 0  # the states react (the comparison is not of two logs)


@pytest.mark.parametrize("seed", range(3))
def test_rollouts_with_braking_agents_match_the_oracle(seed):
    batch = Scenario.stack(_scenes())
    old, new = old_init_agents(batch), ag.init_agents(batch)
    g = torch.Generator().manual_seed(seed)
    xy, _ = batch.target_track()
    ar = torch.arange(len(batch))
    t = batch.current.clone()
    pos, yaw = xy[ar, t], batch.yaw[ar, batch.target, t]
    slow = torch.rand(len(batch), generator=g)  # the target covers a fraction of its logged motion
    while int(t.max()) + 1 < batch.num_steps:
        step = (xy[ar, t + 1] - xy[ar, t]) * slow[:, None] + torch.randn(len(batch), 2, generator=g) * 0.2
        nxt = pos + step
        target_next = (nxt, yaw + 0.05 * torch.randn(len(batch), generator=g), step / batch.dt)
        log_next = xy[ar, t + 1]
        old = old_reactive_step(old, batch, t, target_next, (log_next, (log_next - xy[ar, t]) / batch.dt))
        new = ag.reactive_step(new, batch, t, target_next)
        _assert_same(old, new)
        pos, yaw, t = nxt, target_next[1], t + 1
    assert float(old.lag.max()) > 0.5


def test_gradients_match_the_oracle():
    batch = Scenario.stack(_scenes())
    old, new = _pair(batch, 7)
    g = torch.Generator().manual_seed(7)
    t = torch.randint(0, batch.num_steps - 1, (len(batch),), generator=g)
    target_next, target_log_next = _target_next(batch, t, g, 1.0)
    grads = []
    for step in ("old", "new"):
        inputs = [x.clone().requires_grad_(True) for x in target_next]
        motion = torch.stack((old.lag, old.deficit), -1).requires_grad_(True)
        if step == "old":
            out = old_reactive_step(old.replace(lag=motion[..., 0], deficit=motion[..., 1]), batch, t, tuple(inputs),
                                    target_log_next)
        else:
            out = ag.reactive_step(new.replace(motion=motion), batch, t, tuple(inputs))
        loss = out.track.square().sum() * 1e-3 + out.lag.sum() + out.deficit.square().sum()
        grads.append(torch.autograd.grad(loss, [*inputs, motion]))
    for a, b in zip(*grads):
        torch.testing.assert_close(b, a, atol=1e-4, rtol=1e-4)
    assert float(grads[0][0].abs().max()) > 0  # the target reaches the agents' reactions
