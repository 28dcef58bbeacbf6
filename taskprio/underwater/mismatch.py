r"""Model mismatch: a true plant whose hydrodynamic parameters differ from the controller's.

A controller built on the nominal :class:`~taskprio.underwater.model.UnderwaterModel` is
run against a true model with :func:`perturbed` parameters, per link i:

.. math::
    M_{A,i}^{true} = (1 + \delta_A) M_{A,i}, \quad
    D_{L,i}^{true} = (1 + \delta_D) D_{L,i}, \quad
    D_{Q,i}^{true} = (1 + \delta_D) D_{Q,i}, \quad
    B_i^{true} = (1 + \delta_B) B_i,

(strip-theory drag coefficients scale with :math:`\delta_D` too), and the centre of
buoyancy of the first link (the hull of a vehicle, the head of a snake) moved by
:math:`\Delta r_b` [m] in that link's frame (FRD for a hull). The rigid-body parameters,
thrusters and current are kept: they are the ones a controller knows best.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from taskprio.errors import TaskprioError
from taskprio.underwater.model import UnderwaterModel
from taskprio.underwater.parameters import LinkHydro, StripDrag

__all__ = ["DEFAULT_MODEL_ERROR", "ModelError", "perturbed"]


@dataclass(frozen=True)
class ModelError:
    r"""Relative errors of the true hydrodynamic parameters against the nominal ones.

    Attributes:
        added_mass: :math:`\delta_A`, true added mass = (1 + added_mass) x nominal.
        damping: :math:`\delta_D`, true linear, quadratic and strip damping =
            (1 + damping) x nominal.
        buoyancy: :math:`\delta_B`, true buoyancy = (1 + buoyancy) x nominal.
        center_of_buoyancy: :math:`\Delta r_b` (3,) [m], offset of the first link's centre
            of buoyancy in its frame.
    """

    added_mass: float = 0.0
    damping: float = 0.0
    buoyancy: float = 0.0
    center_of_buoyancy: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        for name in ("added_mass", "damping", "buoyancy"):
            value = float(getattr(self, name))
            if not np.isfinite(value) or value <= -1.0:
                raise TaskprioError(
                    f"model error {name} must be a finite fraction > -1, got {value!r}"
                )
            object.__setattr__(self, name, value)
        offset = tuple(float(x) for x in np.asarray(self.center_of_buoyancy, float).ravel())
        if len(offset) != 3 or not np.all(np.isfinite(offset)):
            raise TaskprioError(
                f"center_of_buoyancy offset must be 3 finite numbers, got {self.center_of_buoyancy}"
            )
        object.__setattr__(self, "center_of_buoyancy", offset)


#: The mismatch of the case studies: 20 % more added mass and 20 % less damping than the
#: controller assumes (the usual uncertainty of identified coefficients), and the hull's
#: centre of buoyancy 5 cm higher (FRD: -z) than the controller puts it, which stiffens
#: the true roll and pitch restoring moments by 5.7 N m/rad. A horizontal offset of 5 cm
#: instead is a constant unmodelled pitch moment of 5.7 N m, more than the PD task
#: feedback of the case studies (no integral action) holds: the vehicle pitches over.
DEFAULT_MODEL_ERROR = ModelError(added_mass=0.2, damping=-0.2, center_of_buoyancy=(0.0, 0.0, -0.05))


def _perturb_link(link: LinkHydro, error: ModelError, offset: np.ndarray) -> LinkHydro:
    ka, kd = 1.0 + error.added_mass, 1.0 + error.damping
    strips = None
    if link.strips is not None:
        s = link.strips
        strips = StripDrag(s.points, s.axis, kd * s.normal_coefficient, kd * s.axial_coefficient)
    return LinkHydro(
        link.frame,
        ka * link.added_mass,
        kd * link.linear_damping,
        kd * link.quadratic_damping,
        (1.0 + error.buoyancy) * link.buoyancy,
        link.center_of_buoyancy + offset,
        strips,
        link.shape,
        link.name,
    )


def perturbed(model: UnderwaterModel, error: ModelError | None) -> UnderwaterModel:
    """The model with its hydrodynamic parameters perturbed by ``error`` (see module doc).

    Args:
        model: the nominal model.
        error: the relative errors (None: the nominal model itself is returned).

    Returns:
        A new model on the same robot, thrusters and current.
    """
    if error is None:
        return model
    zero = np.zeros(3)
    links = [
        _perturb_link(link, error, np.asarray(error.center_of_buoyancy) if i == 0 else zero)
        for i, link in enumerate(model.links)
    ]
    return model.replace_links(links)
