"""rectify: closed-loop training and evaluation of vehicle trajectory predictors.

``import rectify`` registers the Gymnasium environment ``TargetReplay-v0`` and nothing heavier:
it does not import torchrl (which would switch multiprocessing to ``spawn`` for the whole
process). Subpackages:

- :mod:`rectify.envs` — scenario schema, data sources, the batched simulation core and its
  Gymnasium / TorchRL shells;
- :mod:`rectify.policies` — the ``Predictor`` protocol, built-in predictors and LMFormer-D;
- :mod:`rectify.losses` — the weighted closed-loop NLL;
- :mod:`rectify.collectors` — the TorchRL collector and the trainer;
- :mod:`rectify.eval` — closed-loop metrics, evaluation and the paper's experiment.
"""

from __future__ import annotations

__version__ = "0.1.0"

ENV_ID = "TargetReplay-v0"


def _register_envs() -> None:
    import gymnasium

    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="rectify.envs.gym_env:TargetReplayEnv",
            # The env terminates by itself after S = H_pred / H_step steps; no TimeLimit needed.
            disable_env_checker=False,
        )


_register_envs()

__all__ = ["ENV_ID", "__version__"]
