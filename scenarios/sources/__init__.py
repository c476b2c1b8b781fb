"""Data sources: each turns one dataset format into :class:`rectify.scenarios.Scenario` windows.

``synthetic`` (the built-in generator, the default data), ``nuscenes`` (nuscenes-devkit),
``scenarionet`` (ScenarioNet pickles), ``av2`` (Argoverse 2 motion forecasting),
``deepscenario`` (DeepScenario tracks + OpenDRIVE maps, :mod:`.opendrive`). Each adapter module
imports its dataset's reader lazily, so importing this package needs no optional extra.
"""
