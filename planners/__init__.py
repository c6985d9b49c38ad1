"""Risk computation and the planners, shared by both engines.

Importing the package registers the built-in scene planners (`planners.scene`) in
`planners.base.PLANNERS` before any name is looked up, so a plug-in never takes a
built-in's name.
"""

import planners.scene  # noqa: F401 (registers the built-in planners)
from planners.crossing import CrossingController, conflict_risk, time_to_crossing

__all__ = ["CrossingController", "conflict_risk", "time_to_crossing"]
