"""Scenario schema, data sources and the closed-loop simulator (core + Gymnasium/TorchRL shells)."""

from rectify.envs.horizons import Horizons, steps_in
from rectify.envs.scenario import SCHEMA_VERSION, AgentKind, Scenario, ScenarioMeta

__all__ = ["SCHEMA_VERSION", "AgentKind", "Horizons", "Scenario", "ScenarioMeta", "steps_in"]
