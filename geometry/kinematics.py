"""Heading from positions: the one convention shared by the simulator and the synthetic logs.

The simulator's delta-action model moves the target by waypoints and has no heading in its action,
so it infers the heading from the motion. The synthetic generator logs its agents' headings by the
same rule, applied to the same 2 Hz (``dt``) positions, so that replaying a log through the
simulator reproduces the logged headings exactly (a driver model's instantaneous 10 Hz tangent
cannot be recovered from ``dt``-spaced waypoints: up to 0.12 rad apart on lane changes).

Rule, at step ``t`` of a track ``p`` (metres, any fixed frame):

* central displacement ``p_{t+1} − p_{t−1}`` where both neighbours are valid (exact on a circular
  arc driven at constant speed);
* else the one-sided second-order ``3 p_t − 4 p_{t−1} + p_{t−2}`` (backward) or
  ``−3 p_t + 4 p_{t+1} − p_{t+2}`` (forward);
* every form spans ``2 dt``; where it is shorter than ``2 dt · speed_threshold`` (or none is
  available) the step is *not moving* and :func:`hold_heading` keeps the last moving heading.

Pure torch, batched over leading dimensions, differentiable where moving.
"""

from __future__ import annotations

import torch

Tensor = torch.Tensor

#: m/s. Below it a heading is held instead of following the (noisy) motion direction.
DEFAULT_SPEED_THRESHOLD = 0.5


def motion_direction(xy: Tensor, valid: Tensor, dt: float, speed_threshold: float = DEFAULT_SPEED_THRESHOLD,
                     ) -> tuple[Tensor, Tensor]:
    """Direction of motion at every step of tracks and whether the step is moving.

    Args:
        xy: [..., T, 2] metres.
        valid: [..., T] bool; invalid steps are never used as neighbours.
        dt: seconds between steps.
        speed_threshold: m/s.

    Returns:
        ``(direction [..., T] radians, moving [..., T] bool)``; ``direction`` is 0 where not moving.
    """
    if xy.shape[-1] != 2 or valid.shape != xy.shape[:-1]:
        raise ValueError(f"xy must be [..., T, 2] and valid [..., T]; got {list(xy.shape)} and {list(valid.shape)}")
    t = xy.shape[-2]
    # pad two steps each side once; the neighbours are then views (t−2, t−1, t+1, t+2)
    p = torch.cat((xy.new_zeros(*xy.shape[:-2], 2, 2), xy, xy.new_zeros(*xy.shape[:-2], 2, 2)), dim=-2)
    v = torch.cat((valid.new_zeros(*valid.shape[:-1], 2), valid, valid.new_zeros(*valid.shape[:-1], 2)), dim=-1)
    p_m2, p_m1, p_p1, p_p2 = (p[..., i:i + t, :] for i in (0, 1, 3, 4))
    v_m2, v_m1, v_p1, v_p2 = (v[..., i:i + t] for i in (0, 1, 3, 4))
    central_ok = valid & v_m1 & v_p1
    back_ok = valid & v_m1 & v_m2
    fwd_ok = valid & v_p1 & v_p2
    disp = torch.where(central_ok[..., None], p_p1 - p_m1,
                       torch.where(back_ok[..., None], 3 * xy - 4 * p_m1 + p_m2, -3 * xy + 4 * p_p1 - p_p2))
    available = central_ok | back_ok | fwd_ok
    moving = available & (torch.linalg.vector_norm(disp.detach(), dim=-1) > 2 * dt * speed_threshold)
    # safe atan2 inputs: atan2's gradient at (0, 0) is NaN even where the value is not selected
    dx = torch.where(moving, disp[..., 0], torch.ones_like(disp[..., 0]))
    dy = torch.where(moving, disp[..., 1], torch.zeros_like(disp[..., 1]))
    return torch.where(moving, torch.atan2(dy, dx), torch.zeros_like(dx)), moving


def hold_heading(direction: Tensor, moving: Tensor, fallback: Tensor) -> Tensor:
    """Headings ``[..., T]``: ``direction`` where moving, else that of the last moving step before,
    else ``fallback`` (broadcast against ``direction``; e.g. the heading before the track starts)."""
    steps = torch.arange(direction.shape[-1], device=direction.device)
    last = torch.cummax(torch.where(moving, steps, torch.full_like(steps, -1)), dim=-1).values
    held = direction.gather(-1, last.clamp_min(0))
    return torch.where(last >= 0, held, fallback.expand_as(direction))


def track_headings(xy: Tensor, valid: Tensor, fallback: Tensor, dt: float,
                   speed_threshold: float = DEFAULT_SPEED_THRESHOLD) -> Tensor:
    """Headings ``[..., T]`` (radians) of whole tracks by the rule above; ``fallback [..., T]`` is
    used before a track's first moving step (e.g. a parked car's own yaw)."""
    direction, moving = motion_direction(xy, valid, dt, speed_threshold)
    return hold_heading(direction, moving, fallback)
