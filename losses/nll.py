"""The closed-loop objective (paper Eq. 1, CONTRACTS.md "The objective") as a loss module.

For every sample ``s`` of a rollout (``s = 0`` open loop, ``s >= 1`` closed loop)::

    reg_s = sum_{t in gt_mask} sum_{x,y} [ log(2 b) + |y - mu| / b ]      (best mode m*, Laplace)
    cls_s = -log softmax(logits)[m*]                                     ("cross_entropy", default)
          | -log sum_m softmax(logits)_m prod_t L_m^t  (loc/scale detached) ("mixture")
    J_rollout = sum_s lambda_s (reg_s + w_cls * cls_s)

and the loss is the mean of ``J_rollout`` over the rollouts of the batch. ``m*`` is THE best mode
of the contract (``rectify.envs.core.best_mode``: argmin over modes of the mean displacement over
``gt_mask``), so the mode the env executes in training is the mode that is regressed.

Why cross-entropy to the best mode is the default: it trains the classifier on exactly the
winner the regression and the env use, its gradient is bounded from the first step (the mixture
NLL's classification gradient is the posterior responsibility, which for a fresh model with
broad scales is close to uniform and for a trained one collapses to the one-hot best mode
anyway), and it is the HiVT/LMFormer convention. ``"mixture"`` is the literal negative log of
Eq. 1's inner sum, with loc/scale detached so that only the mode logits learn from it (QCNet).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import torch
from rectify.envs.core import best_mode  # THE best-mode rule: one function, used everywhere
from rectify.envs.schema import LABELS, ROLLOUT_ID
from tensordict import TensorDict
from torch import Tensor, nn

NestedKey = str | tuple[str, ...]
Reduction = Literal["mean", "sum", "none"]


def laplace_nll(loc: Tensor, scale: Tensor, target: Tensor, mask: Tensor) -> Tensor:
    """Laplace negative log-likelihood summed over the masked steps and both coordinates.

    Args:
        loc, scale: ``[..., T, 2]`` (scale > 0, metres).
        target: ``[..., T, 2]`` (broadcastable to ``loc``).
        mask: ``[..., T]`` bool (broadcastable); False steps contribute exactly nothing.

    Returns:
        ``[...]``: ``sum_{t in mask} sum_xy log(2 b) + |target - loc| / b``.
    """
    nll = torch.log(2.0 * scale) + (target - loc).abs() / scale  # [..., T, 2]
    nll = torch.where(mask[..., None], nll, torch.zeros_like(nll))  # where, not *: no 0 * inf
    return nll.sum(dim=(-1, -2))


def _clamp_scale(scale: Tensor, min_scale: float) -> Tensor:
    """Clamp in place on a clone under no_grad: values are bounded, gradients pass unchanged."""
    scale = scale.clone()
    with torch.no_grad():
        scale.clamp_(min=min_scale)
    return scale


def loss_input(prediction: Mapping[str, Tensor], labels: Mapping[str, Tensor],
               rollout_id: Tensor | None = None) -> TensorDict:
    """One batch of samples ``[N]`` in the loss's layout from a prediction and its labels.

    Args:
        prediction: the predictor's output (``loc``/``scale`` ``[N, M, T, 2]``, ``logits`` ``[N, M]``, …).
        labels: ``gt_future``, ``gt_mask``, ``sample_index`` (:func:`rectify.envs.core.labels`).
        rollout_id: ``[N]`` int; default ``arange(N)`` (each sample from its own rollout, e.g.
            one sample per rollout of a batch).
    """
    loc = prediction["loc"]
    n = loc.shape[0]
    out = TensorDict({}, batch_size=[n], device=loc.device)
    for key, value in prediction.items():
        if torch.is_tensor(value) and value.shape[:1] == (n,):
            out.set(key, value)
    for key, value in labels.items():
        out.set((LABELS, key), value)
    out.set(ROLLOUT_ID, torch.arange(n, device=loc.device) if rollout_id is None else rollout_id)
    return out


class ClosedLoopNLL(nn.Module):
    """Weighted winner-takes-all Laplace NLL over open- and closed-loop samples.

    Args:
        classification: ``"cross_entropy"`` (default, see the module docstring) or ``"mixture"``.
        classification_weight: ``w_cls`` multiplying the classification term.
        lambdas: the per-sample weight ``lambda_s``: ``"uniform"`` (1 for every ``s``, default),
            ``"linear-decay"`` (``(S - s) / S``, needs ``num_samples``) or a sequence
            ``(lambda_0, lambda_1, …)`` indexed by ``sample_index``.
        num_samples: ``S`` for ``"linear-decay"`` (ignored otherwise).
        min_scale: the Laplace scale is clamped to at least this (metres) without blocking its
            gradient.
        layer_weight: weight of the deep-supervision term (0 = off, default): the same λ-weighted
            WTA regression (each layer's own best mode) for every decoder layer but the last, read
            from ``layer_loc``/``layer_scale`` ``[*lead, D, M, T, 2]`` (``LMFormerD(...,
            return_layers=True)``); reported as ``loss_layers``.
        reduction: ``"mean"`` — mean over rollouts of ``J_rollout``; ``"sum"`` — sum over rollouts;
            ``"none"`` — the λ-weighted term of every sample ``[N]``.

    Input (one layout for every engine — the in-graph unroll, the collector's replay buffer and
    validation; :mod:`rectify.envs.schema`): a TensorDict (or nested mapping) of ``N`` flat samples,
    keys set by :class:`ClosedLoopNLL._AcceptedKeys`: ``loc``/``scale`` ``[N, M, T, 2]``,
    ``logits`` ``[N, M]`` at the root, ``("labels", "gt_future")`` ``[N, T, 2]``, ``("labels",
    "gt_mask")`` ``[N, T]``, ``("labels", "sample_index")`` ``[N]`` and ``rollout_id`` ``[N]``
    (int): ``J_rollout`` sums the samples of one rollout and the mean is over the distinct
    rollouts — whatever order or grouping the samples come in. ``set_keys(rollout_id=None)``
    makes every sample its own rollout (a mean over samples).

    Returns:
        TensorDict with ``loss_regression``, ``loss_classification`` (both λ-weighted and
        reduced, the latter before ``w_cls``) and ``loss = loss_regression + w_cls *
        loss_classification``.

    Examples:
        >>> import torch
        >>> loss_fn = ClosedLoopNLL()
        >>> td = {"loc": torch.zeros(4, 5, 12, 2), "scale": torch.ones(4, 5, 12, 2),
        ...       "logits": torch.zeros(4, 5), "rollout_id": torch.arange(4),
        ...       "labels": {"gt_future": torch.zeros(4, 12, 2),
        ...                  "gt_mask": torch.ones(4, 12, dtype=torch.bool),
        ...                  "sample_index": torch.zeros(4, dtype=torch.long)}}
        >>> round(float(loss_fn(td)["loss"]), 3)  # 24 * log 2 + log 5
        18.245
    """

    @dataclass
    class _AcceptedKeys:
        """Input keys (nested keys allowed, e.g. ``("labels", "gt_future")``)."""

        loc: NestedKey = "loc"
        scale: NestedKey = "scale"
        logits: NestedKey = "logits"
        gt_future: NestedKey = (LABELS, "gt_future")
        gt_mask: NestedKey = (LABELS, "gt_mask")
        sample_index: NestedKey = (LABELS, "sample_index")
        rollout_id: NestedKey | None = ROLLOUT_ID
        layer_loc: NestedKey = "layer_loc"
        layer_scale: NestedKey = "layer_scale"

    def __init__(self, *, classification: Literal["cross_entropy", "mixture"] = "cross_entropy",
                 classification_weight: float = 1.0, lambdas: str | Sequence[float] = "uniform",
                 num_samples: int | None = None, min_scale: float = 1e-3,
                 reduction: Reduction = "mean", layer_weight: float = 0.0,
                 keys: _AcceptedKeys | Mapping | None = None) -> None:
        super().__init__()
        if classification not in ("cross_entropy", "mixture"):
            raise ValueError(f"classification must be 'cross_entropy' or 'mixture', got {classification!r}")
        if reduction not in ("mean", "sum", "none"):
            raise ValueError(f"reduction must be 'mean', 'sum' or 'none', got {reduction!r}")
        if not classification_weight >= 0.0:
            raise ValueError(f"classification_weight must be >= 0, got {classification_weight}")
        if not min_scale > 0.0:
            raise ValueError(f"min_scale must be > 0, got {min_scale}")
        if not layer_weight >= 0.0:
            raise ValueError(f"layer_weight must be >= 0, got {layer_weight}")
        self.layer_weight = float(layer_weight)
        self.classification = classification
        self.classification_weight = float(classification_weight)
        self.min_scale = float(min_scale)
        self.reduction = reduction
        self.lambdas = self._lambda_table(lambdas, num_samples)
        if keys is None:
            keys = self._AcceptedKeys()
        elif isinstance(keys, Mapping):
            keys = self._AcceptedKeys(**keys)
        self.in_keys_ = keys

    @staticmethod
    def _lambda_table(lambdas: str | Sequence[float], num_samples: int | None) -> Tensor | None:
        """None = uniform (1 for every index); else a 1-D tensor indexed by ``sample_index``."""
        if isinstance(lambdas, str):
            if lambdas == "uniform":
                return None
            if lambdas == "linear-decay":
                if num_samples is None or num_samples < 1:
                    raise ValueError("lambdas='linear-decay' needs num_samples = S >= 1 (H_pred / H_step)")
                return (num_samples - torch.arange(num_samples, dtype=torch.float32)) / num_samples
            raise ValueError(f"lambdas must be 'uniform', 'linear-decay' or a sequence of floats, got {lambdas!r}")
        table = torch.as_tensor(list(lambdas), dtype=torch.float32)
        if table.dim() != 1 or table.numel() == 0 or not bool((table >= 0).all()) or not bool(torch.isfinite(table).all()):
            raise ValueError(f"lambdas sequence must be non-empty, finite and >= 0, got {list(lambdas)}")
        return table

    def set_keys(self, **keys: NestedKey | None) -> None:
        """Change input keys (torchrl style), e.g. ``set_keys(gt_future=("labels", "gt_future"))``."""
        for name, value in keys.items():
            if not hasattr(self.in_keys_, name):
                raise ValueError(f"unknown key {name!r}; accepted: {list(vars(self.in_keys_))}")
            setattr(self.in_keys_, name, value)

    def _get(self, data: Mapping, name: str) -> Tensor:
        key = getattr(self.in_keys_, name)
        try:
            if isinstance(key, tuple) and not isinstance(data, TensorDict):
                value = data
                for part in key:
                    value = value[part]
                return value
            return data[key]
        except KeyError:
            raise KeyError(f"ClosedLoopNLL needs {name!r} under key {key!r}; make sure the policy's / "
                           f"collector's out_keys match, or change it with loss.set_keys({name}=...)") from None

    def forward(self, data: Mapping) -> TensorDict:
        k = self.in_keys_
        loc, scale, logits = self._get(data, "loc"), self._get(data, "scale"), self._get(data, "logits")
        gt, mask = self._get(data, "gt_future"), self._get(data, "gt_mask").bool()
        if loc.dim() != 4 or loc.shape[-1] != 2:
            raise ValueError(f"loc must be [N, M, T, 2] (flat samples), got {list(loc.shape)}")
        n, m, t = loc.shape[:3]
        expected = {"scale": (scale, (n, m, t, 2)), "logits": (logits, (n, m)),
                    "gt_future": (gt, (n, t, 2)), "gt_mask": (mask, (n, t))}
        for name, (value, shape) in expected.items():
            if tuple(value.shape) != tuple(shape):
                raise ValueError(f"{name} has shape {list(value.shape)} but loc {list(loc.shape)} needs "
                                 f"{list(shape)}; prediction and labels must share the sample dim and T_pred")
        empty = ~mask.any(-1)
        if bool(empty.any()):
            raise ValueError(f"gt_mask selects no step for {int(empty.sum())} sample(s) (e.g. index "
                             f"{int(empty.nonzero()[0, 0])}); drop such samples (a sample "
                             f"beyond the horizon has no label) or fix the label construction")
        sample_index = self._get(data, "sample_index").long()
        if tuple(sample_index.shape) != (n,):
            raise ValueError(f"sample_index has shape {list(sample_index.shape)}, expected [{n}]")
        weight = self._weights(sample_index).to(loc.dtype)

        scale = _clamp_scale(scale, self.min_scale)
        gt = torch.where(mask[..., None], gt, torch.zeros_like(gt))  # padding may hold anything
        reg, best = self._wta(loc, scale, gt, mask)
        log_pi = torch.log_softmax(logits, dim=-1)
        if self.classification == "cross_entropy":
            cls = -log_pi.gather(1, best[:, None])[:, 0]
        else:
            ll = -laplace_nll(loc.detach(), scale.detach(), gt[:, None], mask[:, None])  # [N, M]
            cls = -torch.logsumexp(log_pi + ll, dim=-1)
        terms = {"loss_regression": reg * weight, "loss_classification": cls * weight}
        if self.layer_weight > 0.0:
            terms["loss_layers"] = self._layers(data, n, m, t, gt, mask) * weight

        if self.reduction != "none":
            if k.rollout_id is None:  # every sample its own rollout
                per_rollout = terms
            else:
                rollout_id = self._get(data, "rollout_id")
                if tuple(rollout_id.shape) != (n,):
                    raise ValueError(f"rollout_id has shape {list(rollout_id.shape)}, expected [{n}]")
                _, inverse = torch.unique(rollout_id, return_inverse=True)
                count = int(inverse.max()) + 1 if n else 0
                # J per rollout: its samples summed first, then the mean over rollouts (Eq. 1)
                per_rollout = {name: v.new_zeros(count).index_add(0, inverse, v) for name, v in terms.items()}
            terms = {name: v.sum() / v.shape[0] if self.reduction == "mean" else v.sum()
                     for name, v in per_rollout.items()}
        loss = terms["loss_regression"] + self.classification_weight * terms["loss_classification"]
        if "loss_layers" in terms:
            loss = loss + self.layer_weight * terms["loss_layers"]
        return TensorDict({**terms, "loss": loss}, batch_size=loss.shape)

    @staticmethod
    def _wta(loc: Tensor, scale: Tensor, gt: Tensor, mask: Tensor) -> tuple[Tensor, Tensor]:
        """Best-mode Laplace NLL ``[N']`` and the best mode ``[N']`` of ``loc [N', M, T, 2]``."""
        best = best_mode(loc.detach(), gt, mask)
        idx = best[:, None, None, None].expand(-1, 1, loc.shape[-2], 2)
        return laplace_nll(loc.gather(1, idx)[:, 0], scale.gather(1, idx)[:, 0], gt, mask), best

    def _layers(self, data: Mapping, n: int, m: int, t: int, gt: Tensor, mask: Tensor) -> Tensor:
        """Deep supervision: sum over decoder layers but the last of the WTA regression ``[N]``."""
        loc, scale = self._get(data, "layer_loc"), self._get(data, "layer_scale")
        if loc.dim() != 5 or loc.shape[0] != n or tuple(loc.shape[2:]) != (m, t, 2) or loc.shape != scale.shape:
            raise ValueError(f"layer_loc/layer_scale must be [{n}, D, {m}, {t}, 2], got "
                             f"{list(loc.shape)} / {list(scale.shape)}; call the model with return_layers=True")
        total = torch.zeros(n, dtype=loc.dtype, device=loc.device)
        for i in range(loc.shape[1] - 1):
            total = total + self._wta(loc[:, i], _clamp_scale(scale[:, i], self.min_scale), gt, mask)[0]
        return total

    def _weights(self, sample_index: Tensor) -> Tensor:
        if bool((sample_index < 0).any()):
            raise ValueError("sample_index must be >= 0")
        if self.lambdas is None:
            return torch.ones(sample_index.shape, device=sample_index.device)
        if int(sample_index.max()) >= self.lambdas.numel():
            raise ValueError(f"sample_index {int(sample_index.max())} has no lambda: the schedule has "
                             f"{self.lambdas.numel()} entries (set num_samples / lambdas for S samples)")
        return self.lambdas.to(sample_index.device)[sample_index]
