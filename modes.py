"""The surrounding agents' modes, defined once and torch-free (configs and command-line
registration import it without loading torch; ``rectify.envs.agents`` implements them).

``"log"``: every other agent replays its log (the paper's simulator). ``"reactive"``: the
non-target vehicles follow their logged paths and brake for what deviates from the log ahead of
them (IDM; ``rectify.envs.agents``).
"""

from __future__ import annotations

AGENT_MODES: tuple[str, ...] = ("log", "reactive")

__all__ = ["AGENT_MODES"]
