"""Controllers built on tasks and the Stack (see the submodules).

CLIK, acceleration-resolved, operational-space (torque-level stacks), whole-body control and
thrust allocation.
"""

from taskprio.control.clik import CLIK, AccelerationController
from taskprio.control.osc import OperationalSpaceController, TorqueStackController

__all__ = ["CLIK", "AccelerationController", "OperationalSpaceController", "TorqueStackController"]
