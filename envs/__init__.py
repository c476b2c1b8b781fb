"""Scenario schema, data sources and the closed-loop simulator (core + Gymnasium/TorchRL shells)."""

from rectify.envs import core
from rectify.envs.core import SimConfig, SimState, StepResult, best_mode, execute_prediction
from rectify.envs.geometry import box_corners, obb_overlap
from rectify.envs.horizons import Horizons, steps_in
from rectify.envs.scenario import SCHEMA_VERSION, AgentKind, Scenario, ScenarioMeta


def __getattr__(name: str):
    # The env shells load lazily: torch_env imports torchrl (which switches multiprocessing to
    # spawn for the whole process), so `import rectify.envs` must not pull it in.
    if name == "TargetReplayEnv":
        from rectify.envs.gym_env import TargetReplayEnv

        return TargetReplayEnv
    if name == "TargetReplayTorchEnv":
        from rectify.envs.torch_env import TargetReplayTorchEnv

        return TargetReplayTorchEnv
    raise AttributeError(f"module 'rectify.envs' has no attribute {name!r}")


# TargetReplayTorchEnv is left out on purpose: `from rectify.envs import *` must not import torchrl.
__all__ = ["SCHEMA_VERSION", "AgentKind", "Horizons", "Scenario", "ScenarioMeta", "SimConfig", "SimState",
           "StepResult", "TargetReplayEnv", "best_mode", "box_corners", "core", "execute_prediction",
           "obb_overlap", "steps_in"]
