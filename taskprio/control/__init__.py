"""Controllers built on tasks and the Stack: CLIK, acceleration-resolved, operational-space,
whole-body and thrust allocation (see the submodules)."""

from taskprio.control.clik import CLIK, AccelerationController

__all__ = ["CLIK", "AccelerationController"]
