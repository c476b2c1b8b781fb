"""Data sources: each turns one dataset format into :class:`rectify.scenarios.Scenario` windows.

``synthetic`` (the built-in generator, the default data), ``nuscenes`` (nuscenes-devkit),
``scenarionet`` (ScenarioNet pickles), ``av2`` (Argoverse 2 motion forecasting),
``deepscenario`` (DeepScenario tracks + OpenDRIVE maps, :mod:`.opendrive`). Each adapter is a
config dataclass plus ``prepare(config, progress=False) -> PreparedSplits``; ``rectify prepare``
(:mod:`rectify.cli.prepare`) builds its flags from the dataclass. Each adapter module imports its
dataset's reader lazily, so importing this package needs no optional extra.
"""
