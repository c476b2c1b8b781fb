"""rectify: closed-loop training and evaluation of vehicle trajectory predictors.

``import rectify`` registers the Gymnasium environment ``TargetReplay-v0`` and nothing heavier:
it does not import torchrl (which would switch multiprocessing to ``spawn`` for the whole
process). Subpackages:

- :mod:`rectify.geometry` — boxes, frames, kinematics, the drivable raster;
- :mod:`rectify.scenarios` — the scenario schema, the data sources and prepared datasets;
- :mod:`rectify.envs` — the batched simulation core and its Gymnasium / TorchRL shells;
- :mod:`rectify.policies` — the ``Predictor`` protocol, baselines, LMFormer-D, checkpoints;
- :mod:`rectify.collectors` — the TorchRL collector and the in-graph rollout;
- :mod:`rectify.losses` — the weighted closed-loop NLL;
- :mod:`rectify.eval` — closed-loop metrics, evaluation, drift and reports;
- :mod:`rectify.training` — the trainer and the gradient-leak audit;
- :mod:`rectify.experiments` — the paper's experiment (``rectify reproduce``).

See docs/ARCHITECTURE.md for the layering.
"""

from __future__ import annotations

import gymnasium

__version__ = "0.1.0"

ENV_ID = "TargetReplay-v0"


def _register_envs() -> None:
    if ENV_ID not in gymnasium.registry:
        gymnasium.register(
            id=ENV_ID,
            entry_point="rectify.envs.gym_env:TargetReplayEnv",
            # The env terminates by itself after S = H_pred / H_step steps; no TimeLimit needed.
            disable_env_checker=False,
        )


_register_envs()

__all__ = ["ENV_ID", "__version__"]
