"""Risk computation and the go/stop crossing controller, shared by both engines."""

from planners.crossing import CrossingController, conflict_risk, time_to_crossing

__all__ = ["CrossingController", "conflict_risk", "time_to_crossing"]
