"""Top-down renderer: image shape, agents/target/holes where the geometry says, frame reuse."""

from __future__ import annotations

import matplotlib.colors as mcolors
import numpy as np
import pytest
import torch
from factories import make_scenario
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from rectify.envs import render
from rectify.envs.render import KIND_COLORS, TARGET_COLOR, draw_scenario, render_frame, view_window
from rectify.scenarios.schema import AgentKind

SIZE = 200
WINDOW = (10.0, 0.0, 25.0)  # x in [-15, 35], y in [-25, 25]


def _pixel(img: np.ndarray, x: float, y: float, window=WINDOW) -> np.ndarray:
    cx, cy, half = window
    h, w = img.shape[:2]
    col = int((x - (cx - half)) / (2 * half) * w)
    row = int(h - 1 - (y - (cy - half)) / (2 * half) * h)
    return img[row, col].astype(int)


def _rgb(color: str) -> np.ndarray:
    return (np.array(mcolors.to_rgb(color)) * 255).round().astype(int)


def test_render_frame_returns_rgb_uint8_of_the_requested_size():
    img = render_frame(make_scenario(), size=(160, 96))
    assert img.shape == (96, 160, 3) and img.dtype == np.uint8
    assert img.std() > 0  # not blank


def test_agents_are_drawn_where_they_are_coloured_by_kind():
    s = make_scenario(num_agents=3)  # target at (0, 0), lead vehicle at (20, 0), other at (-5, 3.5)
    img = render_frame(s, size=(SIZE, SIZE), window=WINDOW)
    assert np.abs(_pixel(img, 0.8, 0.3) - _rgb(TARGET_COLOR)).max() <= 2
    assert np.abs(_pixel(img, 20.8, 0.3) - _rgb(KIND_COLORS[int(AgentKind.VEHICLE)])).max() <= 2
    # the same scenario with the lead vehicle unobserved: that pixel becomes road
    hidden = s.replace(valid=s.valid.clone().index_fill_(0, torch.tensor([1]), False))
    img2 = render_frame(hidden, size=(SIZE, SIZE), window=WINDOW)
    assert np.abs(_pixel(img2, 20.8, 0.3) - _rgb(render.DRIVABLE_COLOR)).max() <= 2
    assert np.array_equal(_pixel(img2, 0.8, 0.3), _pixel(img, 0.8, 0.3))


def test_time_index_moves_the_boxes():
    s = make_scenario(num_agents=2, speed=10.0)  # 5 m per step
    img = render_frame(s, size=(SIZE, SIZE), window=WINDOW, time_index=int(s.current) + 2)
    assert np.abs(_pixel(img, 10.8, 0.3) - _rgb(TARGET_COLOR)).max() <= 2  # target now at x = 10
    assert np.abs(_pixel(img, 0.8, 0.3) - _rgb(TARGET_COLOR)).max() > 30
    with pytest.raises(ValueError, match="time_index"):
        render_frame(s, time_index=s.num_steps)


def test_drivable_holes_are_not_filled():
    s = make_scenario(num_agents=1, with_hole=True)  # hole x in [60, 70], y in [-0.5, 0.5]
    window = (65.0, 0.0, 10.0)
    img = render_frame(s, size=(SIZE, SIZE), window=window, show_future=False, show_lanes=False)
    assert np.abs(_pixel(img, 65.0, 0.0, window) - _rgb(render.BACKGROUND_COLOR)).max() <= 2
    assert np.abs(_pixel(img, 65.0, 3.0, window) - _rgb(render.DRIVABLE_COLOR)).max() <= 2
    assert np.abs(_pixel(img, 65.0, -5.0, window) - _rgb(render.BACKGROUND_COLOR)).max() <= 2


def test_predictions_and_executed_path_change_the_picture():
    s = make_scenario(num_agents=1)
    base = render_frame(s, size=(SIZE, SIZE), window=WINDOW)
    # one mode going straight up from the target: pixels along x = 0, y in (5, 20) change
    pred = torch.stack([torch.zeros(12), torch.linspace(2, 20, 12)], -1)[None]
    img = render_frame(s, size=(SIZE, SIZE), window=WINDOW, predictions=pred, scores=torch.ones(1))
    assert np.abs(_pixel(img, 0.0, 12.0) - _pixel(base, 0.0, 12.0)).max() > 30
    ex = torch.stack([torch.linspace(0, 15, 5), torch.full((5,), -10.0)], -1)
    img = render_frame(s, size=(SIZE, SIZE), window=WINDOW, executed=ex)
    assert np.abs(_pixel(img, 8.0, -10.0) - _rgb(render.EXECUTED_COLOR)).max() <= 40


def test_frames_reuse_one_canvas_and_are_deterministic():
    s = make_scenario()
    a = render_frame(s, size=(120, 80))
    n = len(render._CANVASES)
    b = render_frame(s, size=(120, 80))
    assert len(render._CANVASES) == n
    assert np.array_equal(a, b)


def test_view_window_covers_the_target_track_and_batched_input_works():
    s = make_scenario()  # target from x = -20 to x = 60
    cx, cy, half = view_window(s)
    assert cx == pytest.approx(20.0) and cy == pytest.approx(0.0)
    assert half == pytest.approx(40.0 + render.MARGIN)
    fig = Figure()
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    from rectify.scenarios.schema import Scenario

    draw_scenario(ax, Scenario.stack([make_scenario(num_agents=2), s]), batch_index=1)
    assert ax.get_xlim() == pytest.approx((cx - half, cx + half))
