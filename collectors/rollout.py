"""In-graph closed-loop rollouts: the predictor and the simulation core unrolled for ``S`` samples.

One function serves all three training modes:

* open loop (``max_samples=1``): the single sample ``s = 0`` from the logged history;
* closed loop, detached (``SimConfig.detach=True``, the paper's method): the executed trajectory
  is cut from the graph before it updates the state, so the loss of sample ``s`` only reaches
  the prediction of sample ``s`` — exactly what the collector's replay buffer holds;
* closed loop, differentiable (``detach=False``, CL+Diff): later observations and the frame of
  later labels stay functions of earlier predictions, and the loss back-propagates through them.

The executed mode is chosen by ``SimConfig.mode_selection`` (training: ``"ground_truth"``, the
contract's best mode, as the paper "simulates only the best-matching mode").
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import torch
from rectify.envs import core
from rectify.scenarios.schema import Scenario

Tensor = torch.Tensor
PREDICTION_KEYS = ("loc", "scale", "logits", "trajectories", "scores")


def unroll(predictor: Callable[[Mapping[str, Tensor]], Mapping[str, Tensor]], scenario: Scenario,
           config: core.SimConfig, *, max_samples: int | None = None,
           keep_observations: bool = False) -> dict[str, Tensor]:
    """Roll ``predictor`` out in closed loop and return the samples in the loss's rollout layout.

    Args:
        predictor: a trainable predictor (batched observation → ``loc``, ``scale``, ``logits``,
            ``trajectories``, ``scores``).
        scenario: a batch ``[B]`` of scenarios.
        config: the simulation config (``h_step``, ``detach``, ``mode_selection``).
        max_samples: stop after this many samples (1 = open loop); default all ``S``.
        keep_observations: also return the observations (``obs/<key>``, ``[B, S, …]``) and the
            predictions' autograd leaves are left as they are (for :mod:`rectify.training.audit`).

    Returns:
        ``loc``/``scale`` ``[B, S, M, T_pred, 2]``, ``logits``/``scores`` ``[B, S, M]``,
        ``trajectories`` ``[B, S, M, T_pred, 2]``, ``gt_future`` ``[B, S, T_pred, 2]``,
        ``gt_mask`` ``[B, S, T_pred]``, ``sample_index`` ``[B, S]``, and ``collision`` /
        ``offroad`` ``[B, S]`` (during each sample's executed segment).
    """
    state = core.reset(scenario, config)
    samples: list[dict[str, Tensor]] = []
    while not core.is_done(state, config) and (max_samples is None or len(samples) < max_samples):
        obs, _ = core.observe(state, config)
        lab = core.labels(state, config)
        out = predictor(obs)
        sample = {k: out[k] for k in PREDICTION_KEYS if k in out}
        sample.update(lab)
        if keep_observations:
            sample.update({f"obs/{k}": v for k, v in obs.items()})
        if max_samples is None or len(samples) + 1 < max_samples:
            state, result = core.execute_prediction(state, out["trajectories"], out["scores"], config, labels=lab)
            sample["collision"] = result.collision.any(-1)
            sample["offroad"] = result.offroad.any(-1)
        samples.append(sample)
    keys = set.intersection(*(set(s) for s in samples))
    return {k: torch.stack([s[k] for s in samples], dim=1) for k in sorted(keys)}
