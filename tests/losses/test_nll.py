"""ClosedLoopNLL and laplace_nll: hand-computed values, masking, lambda weighting, layouts,
gradient-preserving scale clamp and error messages."""

from __future__ import annotations

import math

import pytest
import torch
from rectify.losses import ClosedLoopNLL, laplace_nll
from rectify.losses.nll import best_mode
from tensordict import TensorDict

LOG2 = math.log(2.0)


def _sample(n: int = 2, m: int = 2, t: int = 3, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"loc": torch.randn(n, m, t, 2, generator=g), "scale": 0.5 + torch.rand(n, m, t, 2, generator=g),
            "logits": torch.randn(n, m, generator=g), "gt_future": torch.randn(n, t, 2, generator=g),
            "gt_mask": torch.ones(n, t, dtype=torch.bool), "sample_index": torch.zeros(n, dtype=torch.long)}


def test_laplace_nll_matches_a_hand_computation():
    loc = torch.tensor([[[0.0, 0.0], [1.0, 1.0]]])  # [1, T=2, 2]
    scale = torch.tensor([[[1.0, 2.0], [0.5, 1.0]]])
    target = torch.tensor([[[1.0, -2.0], [1.0, 3.0]]])
    mask = torch.tensor([[True, True]])
    # step 0: (log 2 + 1) + (log 4 + 1); step 1: (log 1 + 0) + (log 2 + 2)
    expected = (LOG2 + 1) + (2 * LOG2 + 1) + 0.0 + (LOG2 + 2)
    assert float(laplace_nll(loc, scale, target, mask)[0]) == pytest.approx(expected, rel=1e-6)
    masked = laplace_nll(loc, scale, target, torch.tensor([[True, False]]))
    assert float(masked[0]) == pytest.approx((LOG2 + 1) + (2 * LOG2 + 1), rel=1e-6)


def test_closed_loop_nll_hand_computed_two_modes():
    # mode 1 is the best (exact); its NLL with scale 1 is 2 steps * 2 coords * log 2
    loc = torch.tensor([[[[5.0, 5.0], [5.0, 5.0]], [[1.0, 0.0], [2.0, 0.0]]]])  # [1, M=2, T=2, 2]
    data = {"loc": loc, "scale": torch.ones_like(loc), "logits": torch.tensor([[0.0, math.log(3.0)]]),
            "gt_future": torch.tensor([[[1.0, 0.0], [2.0, 0.0]]]), "gt_mask": torch.ones(1, 2, dtype=torch.bool),
            "sample_index": torch.zeros(1, dtype=torch.long)}
    out = ClosedLoopNLL()(data)
    assert float(out["loss_regression"]) == pytest.approx(4 * LOG2, rel=1e-6)
    assert float(out["loss_classification"]) == pytest.approx(-math.log(0.75), rel=1e-6)
    assert float(out["loss"]) == pytest.approx(4 * LOG2 - math.log(0.75), rel=1e-6)
    # mixture: -log(0.25 * L_0 + 0.75 * L_1), L_m = exp(-nll_m)
    nll0 = 4 * LOG2 + (4 + 5 + 3 + 5)  # |5-1|+|5-0|+|5-2|+|5-0|
    expected = -math.log(0.25 * math.exp(-nll0) + 0.75 * math.exp(-4 * LOG2))
    mix = ClosedLoopNLL(classification="mixture")(data)
    assert float(mix["loss_classification"]) == pytest.approx(expected, rel=1e-5)


def test_best_mode_is_the_contract_rule_and_ignores_masked_steps():
    loc = torch.tensor([[[[0.0, 0.0], [0.0, 0.0]], [[1.0, 0.0], [9.0, 0.0]]]])
    gt = torch.tensor([[[1.0, 0.0], [0.0, 0.0]]])
    assert int(best_mode(loc, gt, torch.tensor([[True, True]]))[0]) == 0  # ADE 0.5 vs 4.5
    assert int(best_mode(loc, gt, torch.tensor([[True, False]]))[0]) == 1  # only step 0 counts


def test_masked_steps_contribute_nothing():
    data = _sample(n=3, t=4)
    data["gt_mask"] = torch.tensor([[True, True, False, False]] * 3)
    base = ClosedLoopNLL()(data)
    changed = dict(data)
    changed["loc"] = data["loc"].clone()
    changed["loc"][..., 2:, :] = 1e6  # huge errors on masked steps (also must not flip the best mode)
    changed["gt_future"] = data["gt_future"].clone()
    changed["gt_future"][:, 2:] = float("nan")
    after = ClosedLoopNLL()(changed)
    torch.testing.assert_close(after["loss"], base["loss"])


def test_lambda_weights_the_samples():
    data = _sample(n=3)
    data["sample_index"] = torch.tensor([0, 1, 2])
    per = ClosedLoopNLL(reduction="none")(data)["loss"]  # uniform: per sample, lambda = 1
    weighted = ClosedLoopNLL(lambdas=(1.0, 0.5, 0.0), reduction="none")(data)["loss"]
    torch.testing.assert_close(weighted, per * torch.tensor([1.0, 0.5, 0.0]))
    decay = ClosedLoopNLL(lambdas="linear-decay", num_samples=3, reduction="sum")(data)["loss"]
    torch.testing.assert_close(decay, (per * torch.tensor([1.0, 2 / 3, 1 / 3])).sum())
    with pytest.raises(ValueError, match="num_samples"):
        ClosedLoopNLL(lambdas="linear-decay")
    with pytest.raises(ValueError, match="sample_index 2 has no lambda"):
        ClosedLoopNLL(lambdas=(1.0, 0.5))(data)


def test_rollout_layout_sums_samples_then_averages_rollouts():
    flat = _sample(n=6, seed=3)
    flat["gt_mask"][3:, 2:] = False  # later samples have shorter labels
    flat["sample_index"] = torch.tensor([0, 1, 2, 0, 1, 2])
    per = ClosedLoopNLL(reduction="none", lambdas=(1.0, 2.0, 3.0))(flat)["loss"]
    rollout = {k: v.reshape(2, 3, *v.shape[1:]) for k, v in flat.items()}
    del rollout["sample_index"]  # optional in the rollout layout: 0 … S-1
    loss = ClosedLoopNLL(reduction="none", lambdas=(1.0, 2.0, 3.0))(rollout)["loss"]
    torch.testing.assert_close(loss, per.view(2, 3).sum(1))
    mean = ClosedLoopNLL(lambdas=(1.0, 2.0, 3.0))(rollout)["loss"]
    torch.testing.assert_close(mean, per.sum() / 2)
    flat["rollout_id"] = torch.tensor([7, 7, 7, 9, 9, 9])
    by_id = ClosedLoopNLL(lambdas=(1.0, 2.0, 3.0), keys={"rollout_id": "rollout_id"})(flat)["loss"]
    torch.testing.assert_close(by_id, mean)
    without_id = ClosedLoopNLL(lambdas=(1.0, 2.0, 3.0))(flat)["loss"]
    torch.testing.assert_close(without_id, per.mean())


def test_scale_clamp_keeps_the_gradient():
    data = _sample(n=1, m=1, t=1)
    scale = torch.full((1, 1, 1, 2), 1e-6, requires_grad=True)
    data["scale"] = scale
    data["loc"] = data["gt_future"][:, None].clone()  # zero error: d/db log(2b) = 1/b at the clamp
    out = ClosedLoopNLL(min_scale=0.1)(data)
    assert float(out["loss_regression"].detach()) == pytest.approx(2 * math.log(0.2), rel=1e-5)
    out["loss"].backward()
    assert scale.grad is not None and bool((scale.grad.abs() > 0).all())
    torch.testing.assert_close(scale.grad, torch.full_like(scale, 10.0))


def test_nested_keys_and_tensordict_input():
    d = _sample(n=2)
    td = TensorDict({"loc": d["loc"], "scale": d["scale"], "logits": d["logits"],
                     "labels": {"gt_future": d["gt_future"], "gt_mask": d["gt_mask"],
                                "sample_index": d["sample_index"]}}, batch_size=[2])
    loss_fn = ClosedLoopNLL()
    loss_fn.set_keys(gt_future=("labels", "gt_future"), gt_mask=("labels", "gt_mask"),
                     sample_index=("labels", "sample_index"))
    torch.testing.assert_close(loss_fn(td)["loss"], ClosedLoopNLL()(d)["loss"])
    with pytest.raises(KeyError, match="set_keys"):
        ClosedLoopNLL()(td)


def test_bad_inputs_say_what_to_fix():
    d = _sample(n=2, t=3)
    with pytest.raises(ValueError, match="gt_future has shape"):
        ClosedLoopNLL()(dict(d, gt_future=d["gt_future"][:, :2]))
    with pytest.raises(ValueError, match="gt_mask selects no step"):
        ClosedLoopNLL()(dict(d, gt_mask=torch.tensor([[True, True, True], [False, False, False]])))
    with pytest.raises(ValueError, match="reduction"):
        ClosedLoopNLL(reduction="avg")
    with pytest.raises(ValueError, match="classification"):
        ClosedLoopNLL(classification="focal")


def test_sum_and_mean_reductions_are_consistent():
    d = _sample(n=4, seed=5)
    none = ClosedLoopNLL(reduction="none")(d)
    assert none["loss"].shape == (4,)
    torch.testing.assert_close(ClosedLoopNLL(reduction="sum")(d)["loss"], none["loss"].sum())
    torch.testing.assert_close(ClosedLoopNLL()(d)["loss"], none["loss"].mean())
    torch.testing.assert_close(none["loss"], none["loss_regression"] + none["loss_classification"])


def test_deep_supervision_adds_the_earlier_layers():
    d = _sample(n=3, m=2, t=3, seed=8)
    g = torch.Generator().manual_seed(2)
    early = torch.randn(3, 2, 3, 2, generator=g)
    d["layer_loc"] = torch.stack([early, d["loc"]], 1)  # [N, D=2, M, T, 2]; last = final layer
    d["layer_scale"] = torch.stack([d["scale"], d["scale"]], 1)
    out = ClosedLoopNLL(layer_weight=0.5)(d)
    plain = ClosedLoopNLL()(d)
    expected_layers = ClosedLoopNLL()(dict(d, loc=early))["loss_regression"]
    torch.testing.assert_close(out["loss_layers"], expected_layers)
    torch.testing.assert_close(out["loss"], plain["loss"] + 0.5 * expected_layers)
    assert "loss_layers" not in plain.keys()
    with pytest.raises(ValueError, match="return_layers=True"):
        ClosedLoopNLL(layer_weight=0.5)(dict(d, layer_loc=d["layer_loc"][:, :, :1]))
