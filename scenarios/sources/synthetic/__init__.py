"""Built-in procedural scenario generator (the default data source).

``generate_scenario(SyntheticConfig(seed=s), i)`` is deterministic in ``(s, i)``; ``generate``
streams many (optionally on a process pool). See :mod:`.maps` (map families), :mod:`.traffic`
(the 10 Hz driver model) and :mod:`.generator` (target choice, packing, guarantees).
"""

from rectify.scenarios.sources.synthetic.generator import (
    MANOEUVRES,
    SyntheticConfig,
    classify_manoeuvre,
    generate,
    generate_scenario,
    generate_scenario_info,
)
from rectify.scenarios.sources.synthetic.maps import MAP_FAMILIES

__all__ = ["MANOEUVRES", "MAP_FAMILIES", "SyntheticConfig", "classify_manoeuvre", "generate",
           "generate_scenario", "generate_scenario_info"]
