r"""Per-link hydrodynamic parameters and the helpers that build them.

Every quantity of a :class:`LinkHydro` is stated in one Pinocchio frame of the robot (its
``frame``): the origin of that frame is the reference point, its axes are the body axes of
the link (Fossen's FRD axes for a vehicle hull). With the body twist of that frame
:math:`V = [v; \omega]` (Pinocchio ``LOCAL``) and the relative twist
:math:`V_r = V - [R^T v_c; 0]` (:math:`v_c` the current in the world, :math:`R` the frame's
world rotation), the link contributes, on the left-hand side of the equations of motion,

.. math::
    w = M_A \dot V_r + \mathrm{crf}(V_r) M_A V_r + D_L V_r + D_Q (|V_r| \circ V_r)
        + w_{strip}(V_r) + g_b(R)

with :math:`\mathrm{crf}(V) = [[S(\omega), 0], [S(v), S(\omega)]]` (Kirchhoff's equations,
which include the Munk moment), :math:`g_b = -[f_b; r_b \times f_b]`,
:math:`f_b = -R^T [0, 0, B]` the buoyancy in the NED world (z down), and
:math:`w_{strip}` the strip-theory drag of :class:`StripDrag` (quadratic cross-flow and
axial drag integrated along the link axis, which keeps the translation-rotation coupling
that a diagonal quadratic damping loses). Weights are the rigid bodies' masses of the
Pinocchio model, acting at their centres of mass.

References: Fossen, *Handbook of Marine Craft Hydrodynamics and Motion Control* (2011),
ch. 6-8; Schmidt-Didlauskies, Sorensen, Pettersen (2018); Lamb, *Hydrodynamics* (1932) §373.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from numpy.typing import ArrayLike, NDArray

from taskprio._validation import as_matrix, as_vector, positive
from taskprio.errors import TaskprioError

__all__ = [
    "DEFAULT_GRAVITY",
    "SEAWATER_DENSITY",
    "Ellipsoid",
    "LinkHydro",
    "StripDrag",
    "cylinder_inertia",
    "cylinder_link",
    "lamb_k_factors",
    "spheroid_added_mass",
    "spheroid_hull",
]

Array = NDArray[np.float64]

#: Density of sea water [kg/m^3] used by the helpers unless told otherwise.
SEAWATER_DENSITY = 1025.0
#: Standard gravity [m/s^2].
DEFAULT_GRAVITY = 9.81
#: Drag coefficient of a circular cylinder in cross flow at the Reynolds numbers of small
#: vehicles (1e4-1e5, subcritical), Hoerner (1965).
CYLINDER_DRAG_COEFFICIENT = 1.2
#: Skin-friction coefficient for axial flow along a link (turbulent flat plate at Re ~ 1e6).
SKIN_FRICTION_COEFFICIENT = 0.01


def _finite(value: float, name: str) -> float:
    """``value`` as a float if it is a finite real number, else a TaskprioError naming it."""
    try:
        v = float(value)
    except (TypeError, ValueError) as e:
        raise TaskprioError(f"{name} must be a real number, got {value!r}") from e
    if not math.isfinite(v):
        raise TaskprioError(f"{name} must be finite, got {value!r}")
    return v


def _square(value: ArrayLike | None, name: str) -> Array:
    if value is None:
        return np.zeros((6, 6))
    a = as_matrix(value, name)
    if a.shape != (6, 6):
        raise TaskprioError(f"{name} must be 6 x 6, got shape {a.shape}")
    return a.copy()


def _psd(a: Array, name: str, *, symmetric: bool) -> None:
    scale = max(float(np.max(np.abs(a))), 1.0)
    if symmetric and np.max(np.abs(a - a.T)) > 1e-9 * scale:
        raise TaskprioError(f"{name} must be symmetric")
    sym = 0.5 * (a + a.T)
    if np.min(np.linalg.eigvalsh(sym)) < -1e-9 * scale:
        raise TaskprioError(
            f"{name} must be positive semidefinite (SNAME derivatives enter with a minus sign: "
            "M_A = -diag(X_udot, ...), D = -diag(X_u, ...))"
        )


@dataclass(frozen=True)
class Ellipsoid:
    """An ellipsoidal hull shape, used by the MuJoCo fluid plant (and for the record).

    Attributes:
        semi_axes: semi-axes (a, b, c) along the frame's x, y, z [m].
        center: centre of the ellipsoid in the frame [m].
    """

    semi_axes: tuple[float, float, float]
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        axes = as_vector(self.semi_axes, "semi_axes", size=3)
        if np.any(axes <= 0):
            raise TaskprioError(f"semi_axes must be > 0, got {axes.tolist()}")
        center = as_vector(self.center, "center", size=3)
        object.__setattr__(self, "semi_axes", tuple(float(x) for x in axes))
        object.__setattr__(self, "center", tuple(float(x) for x in center))


@dataclass(frozen=True)
class StripDrag:
    r"""Quadratic drag integrated over strips along a link axis (strip theory).

    Strip k at :math:`p_k` (frame coordinates, on the axis :math:`e`) moves with
    :math:`v_k = v_r + \omega \times p_k`; its axial part :math:`v_{a} = (e^T v_k) e` and
    normal part :math:`v_n = v_k - v_a` give the force
    :math:`f_k = -c_n |v_n| v_n - c_a |v_a| v_a` [N], and the link the wrench
    :math:`[\sum f_k; \sum p_k \times f_k]` (acting on the link; the damping on the
    left-hand side is its negative). It dissipates: :math:`V_r^T w \le 0`.

    Attributes:
        points: strip centres (n, 3) in the frame [m].
        axis: unit axis e of the link in the frame.
        normal_coefficient: :math:`c_n = \tfrac12 \rho C_d (2r) \Delta s` per strip [kg/m].
        axial_coefficient: :math:`c_a = \tfrac12 \rho C_f \pi (2r) \Delta s` per strip [kg/m].
    """

    points: Array
    axis: Array
    normal_coefficient: float
    axial_coefficient: float

    def __post_init__(self) -> None:
        points = as_matrix(self.points, "points", cols=3).copy()
        axis = as_vector(self.axis, "axis", size=3).copy()
        if abs(float(np.linalg.norm(axis)) - 1.0) > 1e-9:
            raise TaskprioError(f"axis must be a unit vector, got {axis.tolist()}")
        for a in (points, axis):
            a.flags.writeable = False
        object.__setattr__(self, "points", points)
        object.__setattr__(self, "axis", axis)
        for key in ("normal_coefficient", "axial_coefficient"):
            object.__setattr__(self, key, positive(getattr(self, key), key, allow_zero=True))

    def wrench(self, twist: Array) -> Array:
        """Drag wrench [F; tau] acting on the link for the relative body twist (6,)."""
        v, w = twist[:3], twist[3:]
        p = self.points
        vel = v + _cross_rows(w, p)
        along = vel @ self.axis
        v_a = along[:, None] * self.axis
        v_n = vel - v_a
        speed_n = np.sqrt(np.einsum("ij,ij->i", v_n, v_n))
        f = (-self.normal_coefficient * speed_n)[:, None] * v_n
        f -= (self.axial_coefficient * np.abs(along))[:, None] * v_a
        return np.concatenate([f.sum(axis=0), _cross_pairs(p, f).sum(axis=0)])


def _cross_rows(w: Array, p: Array) -> Array:
    """Cross product w x p_k for every row p_k of p (n, 3)."""
    out = np.empty_like(p)
    out[:, 0] = w[1] * p[:, 2] - w[2] * p[:, 1]
    out[:, 1] = w[2] * p[:, 0] - w[0] * p[:, 2]
    out[:, 2] = w[0] * p[:, 1] - w[1] * p[:, 0]
    return out


def _cross_pairs(a: Array, b: Array) -> Array:
    """a_k x b_k row by row for (n, 3) arrays."""
    out = np.empty_like(a)
    out[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    out[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    out[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return out


@dataclass(frozen=True)
class LinkHydro:
    r"""Hydrodynamic parameters of one rigid link, stated in the Pinocchio frame ``frame``.

    Attributes:
        frame: name of the robot frame whose origin is the reference point and whose axes
            are the body axes of every quantity below.
        added_mass: :math:`M_A` (6, 6) [kg, kg m, kg m^2], symmetric positive semidefinite.
        linear_damping: :math:`D_L` (6, 6), positive semidefinite, on the left-hand side.
        quadratic_damping: :math:`D_Q` (6, 6), positive semidefinite, multiplying
            :math:`|V_r| \circ V_r` (Fossen's :math:`-\mathrm{diag}(X_{u|u|}, \dots)`); it is
            evaluated at the frame's origin (a quadratic law is not shifted between points).
        buoyancy: :math:`B = \rho g \nabla` [N].
        center_of_buoyancy: :math:`r_b` in the frame [m].
        strips: optional strip-theory drag along the link.
        shape: optional ellipsoid of the hull (for the MuJoCo fluid plant).
        name: a label (defaults to the frame name).
    """

    frame: str
    added_mass: Array = field(default_factory=lambda: np.zeros((6, 6)))
    linear_damping: Array = field(default_factory=lambda: np.zeros((6, 6)))
    quadratic_damping: Array = field(default_factory=lambda: np.zeros((6, 6)))
    buoyancy: float = 0.0
    center_of_buoyancy: Array = field(default_factory=lambda: np.zeros(3))
    strips: StripDrag | None = None
    shape: Ellipsoid | None = None
    name: str = ""

    def __post_init__(self) -> None:
        if not isinstance(self.frame, str) or not self.frame:
            raise TaskprioError(f"frame must be a frame name, got {self.frame!r}")
        if not isinstance(self.name, str):
            raise TaskprioError(f"name must be a string, got {self.name!r}")
        for key, kind in (("strips", StripDrag), ("shape", Ellipsoid)):
            value = getattr(self, key)
            if value is not None and not isinstance(value, kind):
                raise TaskprioError(
                    f"{key} must be a {kind.__name__} or None, got {type(value).__name__}"
                )
        ma = _square(self.added_mass, "added_mass")
        dl = _square(self.linear_damping, "linear_damping")
        dq = _square(self.quadratic_damping, "quadratic_damping")
        _psd(ma, "added_mass", symmetric=True)
        _psd(dl, "linear_damping", symmetric=False)
        _psd(dq, "quadratic_damping", symmetric=False)
        for a in (ma, dl, dq):
            a.flags.writeable = False
        rb = as_vector(self.center_of_buoyancy, "center_of_buoyancy", size=3).copy()
        rb.flags.writeable = False
        object.__setattr__(self, "added_mass", ma)
        object.__setattr__(self, "linear_damping", dl)
        object.__setattr__(self, "quadratic_damping", dq)
        object.__setattr__(self, "center_of_buoyancy", rb)
        object.__setattr__(self, "buoyancy", positive(self.buoyancy, "buoyancy", allow_zero=True))
        if not self.name:
            object.__setattr__(self, "name", self.frame)

    @classmethod
    def from_sname(
        cls,
        frame: str,
        *,
        added_mass: Sequence[float] = (0.0,) * 6,
        linear: Sequence[float] = (0.0,) * 6,
        quadratic: Sequence[float] = (0.0,) * 6,
        buoyancy: float = 0.0,
        center_of_buoyancy: ArrayLike = (0.0, 0.0, 0.0),
        shape: Ellipsoid | None = None,
        name: str = "",
    ) -> LinkHydro:
        r"""Diagonal parameters from a Fossen-style table of SNAME hydrodynamic derivatives.

        Args:
            frame: the robot frame the table refers to.
            added_mass: :math:`(X_{\dot u}, Y_{\dot v}, Z_{\dot w}, K_{\dot p}, M_{\dot q},
                N_{\dot r})`, negative by the SNAME convention; :math:`M_A = -\mathrm{diag}`.
            linear: :math:`(X_u, Y_v, Z_w, K_p, M_q, N_r)` (<= 0); :math:`D_L = -\mathrm{diag}`.
            quadratic: :math:`(X_{u|u|}, \dots, N_{r|r|})` (<= 0);
                :math:`D_Q = -\mathrm{diag}`.
            buoyancy: B [N].
            center_of_buoyancy: :math:`r_b` [m].
            shape: optional hull ellipsoid for the MuJoCo plant.
            name: label (defaults to the frame name).
        """
        ma = -np.diag(as_vector(added_mass, "added_mass", size=6))
        dl = -np.diag(as_vector(linear, "linear", size=6))
        dq = -np.diag(as_vector(quadratic, "quadratic", size=6))
        rb = as_vector(center_of_buoyancy, "center_of_buoyancy", size=3)
        return cls(frame, ma, dl, dq, buoyancy, rb, shape=shape, name=name)

    def scaled(self, factor: float) -> LinkHydro:
        """A copy with added mass, damping and buoyancy scaled by ``factor`` (0 removes them).

        Raises:
            TaskprioError: ``factor`` is not finite and >= 0.
        """
        factor = positive(factor, "factor", allow_zero=True)
        strips = None
        if self.strips is not None and factor != 0.0:
            s = self.strips
            strips = StripDrag(
                s.points, s.axis, factor * s.normal_coefficient, factor * s.axial_coefficient
            )
        return LinkHydro(
            self.frame,
            factor * self.added_mass,
            factor * self.linear_damping,
            factor * self.quadratic_damping,
            factor * self.buoyancy,
            self.center_of_buoyancy,
            strips,
            self.shape,
            self.name,
        )


def lamb_k_factors(a: float, b: float) -> tuple[float, float, float]:
    r"""Lamb's added-mass factors of a prolate spheroid (semi-axes a > b = c).

    With the eccentricity :math:`e = \sqrt{1 - (b/a)^2}`,

    .. math::
        \alpha_0 = \frac{2 (1 - e^2)}{e^3}\Bigl(\tfrac12 \ln\frac{1+e}{1-e} - e\Bigr), \quad
        \beta_0 = \frac{1}{e^2} - \frac{1 - e^2}{2 e^3} \ln\frac{1+e}{1-e},

    :math:`k_1 = \alpha_0 / (2 - \alpha_0)` (axial), :math:`k_2 = \beta_0 / (2 - \beta_0)`
    (lateral), :math:`k' = e^4 (\beta_0 - \alpha_0) / ((2 - e^2)(2 e^2 - (2 - e^2)
    (\beta_0 - \alpha_0)))` (rotation about a lateral axis). Lamb (1932) §373; Fossen (2011)
    §6.4.

    Returns:
        (k1, k2, k_prime).
    """
    a, b = positive(a, "a"), positive(b, "b")
    if b >= a:
        raise TaskprioError(f"a prolate spheroid needs a > b, got a={a}, b={b}")
    e = math.sqrt(1.0 - (b / a) ** 2)
    log = math.log((1.0 + e) / (1.0 - e))
    alpha0 = 2.0 * (1.0 - e * e) / e**3 * (0.5 * log - e)
    beta0 = 1.0 / e**2 - (1.0 - e * e) / (2.0 * e**3) * log
    k1 = alpha0 / (2.0 - alpha0)
    k2 = beta0 / (2.0 - beta0)
    d = beta0 - alpha0
    kp = e**4 * d / ((2.0 - e * e) * (2.0 * e * e - (2.0 - e * e) * d))
    return k1, k2, kp


def spheroid_added_mass(
    length: float, diameter: float, *, rho: float = SEAWATER_DENSITY, roll_factor: float = 0.0
) -> Array:
    r"""Added mass (6, 6) of a prolate spheroid about its centre, axis along x.

    :math:`M_A = \mathrm{diag}(k_1 m, k_2 m, k_2 m, r_{44} I_x, k' I_y, k' I_y)` with the
    displaced mass :math:`m = \tfrac43 \pi \rho a b^2`, :math:`I_x = \tfrac25 m b^2`,
    :math:`I_y = \tfrac15 m (a^2 + b^2)`. Potential flow gives no roll added mass; Fossen's
    REMUS 100 model uses ``roll_factor`` :math:`r_{44} = 0.3`.

    Args:
        length: the spheroid's length 2a [m].
        diameter: the spheroid's diameter 2b [m].
        rho: fluid density [kg/m^3].
        roll_factor: :math:`r_{44}`, the roll added inertia as a fraction of :math:`I_x`.
    """
    a, b = 0.5 * positive(length, "length"), 0.5 * positive(diameter, "diameter")
    rho = positive(rho, "rho")
    roll_factor = positive(roll_factor, "roll_factor", allow_zero=True)
    k1, k2, kp = lamb_k_factors(a, b)
    m = 4.0 / 3.0 * math.pi * rho * a * b * b
    ix = 0.4 * m * b * b
    iy = 0.2 * m * (a * a + b * b)
    return np.diag([k1 * m, k2 * m, k2 * m, roll_factor * ix, kp * iy, kp * iy])


def spheroid_hull(
    frame: str,
    *,
    length: float,
    diameter: float,
    rho: float = SEAWATER_DENSITY,
    gravity: float = DEFAULT_GRAVITY,
    roll_factor: float = 0.0,
    linear_damping: ArrayLike | None = None,
    quadratic_damping: ArrayLike | None = None,
) -> LinkHydro:
    r"""A prolate-spheroid hull centred at the frame origin, axis along the frame's x.

    Added mass from :func:`spheroid_added_mass`, buoyancy :math:`\rho g \nabla` at the
    centre, optional damping matrices (6, 6).
    """
    ma = spheroid_added_mass(length, diameter, rho=rho, roll_factor=roll_factor)
    gravity = positive(gravity, "gravity")
    volume = math.pi / 6.0 * length * diameter**2
    a, b = 0.5 * length, 0.5 * diameter
    return LinkHydro(
        frame,
        ma,
        _square(linear_damping, "linear_damping"),
        _square(quadratic_damping, "quadratic_damping"),
        rho * gravity * volume,
        np.zeros(3),
        shape=Ellipsoid((a, b, b)),
    )


def cylinder_inertia(mass: float, radius: float, length: float, start: float = 0.0) -> pin.Inertia:
    """Uniform solid cylinder along the frame's x from ``start`` to ``start + length``.

    Args:
        mass: the cylinder's mass [kg] (> 0).
        radius: the cylinder's radius [m] (> 0).
        length: the cylinder's length [m] (> 0).
        start: the x where the cylinder begins [m]; it spans start to start + length.

    Raises:
        TaskprioError: a mass, radius or length not finite and > 0, or a start not finite.
    """
    mass, radius, length = (
        positive(mass, "mass"),
        positive(radius, "radius"),
        positive(length, "length"),
    )
    start = _finite(start, "start")
    axial = 0.5 * mass * radius**2
    normal = mass * (3.0 * radius**2 + length**2) / 12.0
    return pin.Inertia(
        mass, np.array([start + 0.5 * length, 0.0, 0.0]), np.diag([axial, normal, normal])
    )


def cylinder_link(
    frame: str,
    *,
    radius: float,
    length: float,
    start: float = 0.0,
    rho: float = SEAWATER_DENSITY,
    gravity: float = DEFAULT_GRAVITY,
    added_mass_coefficient: float = 1.0,
    drag_coefficient: float = CYLINDER_DRAG_COEFFICIENT,
    skin_friction: float = SKIN_FRICTION_COEFFICIENT,
    surge_added_mass: bool = True,
    n_strips: int = 8,
) -> LinkHydro:
    r"""A cylinder link along the frame's x axis, from ``start`` to ``start + length`` [m].

    Added mass by strip theory, integrated exactly over :math:`s \in [s_0, s_1]`: each strip
    carries :math:`m_a = C_a \rho \pi r^2` per metre in sway and heave, so about the frame
    origin

    .. math::
        M_{A,vv} = M_{A,ww} = m_a L,\quad M_{A,vr} = -M_{A,wq} = m_a S_1,\quad
        M_{A,qq} = M_{A,rr} = m_a S_2,

    :math:`S_1 = (s_1^2 - s_0^2)/2`, :math:`S_2 = (s_1^3 - s_0^3)/3` (for a centred link
    :math:`S_2 = L^3/12`); roll 0; surge :math:`k_1 \rho \pi r^2 L` from Lamb's factor of the
    spheroid of the same length and radius (``surge_added_mass``). Drag by
    :class:`StripDrag` with ``n_strips`` strips: normal
    :math:`\tfrac12 \rho C_d (2r) \Delta s |v_n| v_n`, axial
    :math:`\tfrac12 \rho C_f \pi (2r) \Delta s |u| u`. Buoyancy :math:`\rho g \pi r^2 L` at
    the middle of the axis.
    """
    r, L = positive(radius, "radius"), positive(length, "length")
    rho, gravity = positive(rho, "rho"), positive(gravity, "gravity")
    for key, value in (
        ("added_mass_coefficient", added_mass_coefficient),
        ("drag_coefficient", drag_coefficient),
        ("skin_friction", skin_friction),
    ):
        positive(value, key, allow_zero=True)
    if isinstance(n_strips, bool) or not isinstance(n_strips, int | np.integer) or n_strips < 1:
        raise TaskprioError(f"n_strips must be a positive integer, got {n_strips!r}")
    s0 = _finite(start, "start")
    s1 = s0 + L
    ma_line = added_mass_coefficient * rho * math.pi * r * r
    S1 = 0.5 * (s1**2 - s0**2)
    S2 = (s1**3 - s0**3) / 3.0
    ma = np.zeros((6, 6))
    ma[1, 1] = ma[2, 2] = ma_line * L
    ma[1, 5] = ma[5, 1] = ma_line * S1
    ma[2, 4] = ma[4, 2] = -ma_line * S1
    ma[4, 4] = ma[5, 5] = ma_line * S2
    if surge_added_mass and L > 2.0 * r:
        k1, _, _ = lamb_k_factors(0.5 * L, r)
        ma[0, 0] = k1 * rho * math.pi * r * r * L
    ds = L / n_strips
    s = s0 + ds * (np.arange(n_strips) + 0.5)
    points = np.column_stack([s, np.zeros(n_strips), np.zeros(n_strips)])
    strips = StripDrag(
        points,
        np.array([1.0, 0.0, 0.0]),
        0.5 * rho * drag_coefficient * 2.0 * r * ds,
        0.5 * rho * skin_friction * math.pi * 2.0 * r * ds,
    )
    buoyancy = rho * gravity * math.pi * r * r * L
    return LinkHydro(
        frame,
        ma,
        np.zeros((6, 6)),
        np.zeros((6, 6)),
        buoyancy,
        np.array([s0 + 0.5 * L, 0.0, 0.0]),
        strips,
        Ellipsoid((0.5 * L, r, r), (s0 + 0.5 * L, 0.0, 0.0)),
    )
