"""Helicopter parameters as frozen dataclasses, validated on construction.

The values themselves live in ``configs/*.yaml`` (read by
``companion.config``); this module only knows what a physically meaningful
set is. Derived quantities (inverse inertia, the packed array the kernels
read, hover trim) are computed from the fields, never stored beside them.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

# Index of each input in u = [M_phi, M_theta, T_M, T_T] (Eq. 5).
U_ROLL, U_PITCH, U_MAIN, U_TAIL = 0, 1, 2, 3
INPUT_NAMES = ("roll_moment_nm", "pitch_moment_nm", "main_thrust_n", "tail_thrust_n")

# Layout of the packed parameter array that the numba kernels read.
HP_M = 0  # mass [kg]
HP_G = 1  # gravity [m/s^2]
HP_I = 2  # inertia, 9 entries row-major [kg m^2]
HP_IINV = 11  # inverse inertia, 9 entries row-major
HP_LR = 20  # l_r [m]
HP_LT = 21  # l_t [m]
HP_KM = 22  # k_m [m]
HP_CD = 23  # linear body drag x, y, z [N s/m]
HP_D = 26  # control point offset, body frame [m]
HP_SIZE = 29


class ParamError(ValueError):
    """A parameter is non-physical; ``key`` is its dotted name in the file."""

    def __init__(self, key: str, message: str) -> None:
        super().__init__(f"{key}: {message}")
        self.key = key
        self.message = message


@dataclass(frozen=True)
class ActuatorLimits:
    """Bounds of each input, (min, max) in SI units."""

    roll_moment_nm: tuple[float, float]
    pitch_moment_nm: tuple[float, float]
    main_thrust_n: tuple[float, float]
    tail_thrust_n: tuple[float, float]

    def __post_init__(self) -> None:
        for name in INPUT_NAMES:
            lo, hi = getattr(self, name)
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise ParamError(f"limits.{name}", f"bounds must be finite (got [{lo}, {hi}])")
            if not lo < hi:
                raise ParamError(f"limits.{name}", f"limits inverted: min {lo} must be below max {hi}")
        if self.main_thrust_n[0] < 0.0:
            raise ParamError("limits.main_thrust_n", "a main rotor cannot push down: min must be >= 0")

    @property
    def lower(self) -> np.ndarray:
        """Lower bounds in the order of u."""
        return np.array([getattr(self, n)[0] for n in INPUT_NAMES])

    @property
    def upper(self) -> np.ndarray:
        """Upper bounds in the order of u."""
        return np.array([getattr(self, n)[1] for n in INPUT_NAMES])


@dataclass(frozen=True)
class HeliParams:
    """The model of Eqs. (1)-(6): rigid body, rotor forces as inputs.

    Frames: inertial NED (z down), body FRD. ``inertia_kgm2`` is the full
    symmetric tensor about the centre of gravity in the body frame.
    """

    mass_kg: float
    inertia_kgm2: tuple[tuple[float, float, float], ...]
    main_rotor_offset_m: float  # l_r of Eq. (6)
    tail_arm_m: float  # l_t of Eq. (6)
    torque_coeff_m: float  # k_m of Eq. (6): rotor torque per unit thrust
    drag_nspm: tuple[float, float, float]  # linear body drag, f_dB = -C v_B
    control_point_m: tuple[float, float, float]  # d of Eq. (8), body frame
    limits: ActuatorLimits
    gravity_mps2: float = 9.81
    name: str = field(default="helicopter", compare=False)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.mass_kg) and self.mass_kg > 0.0):
            raise ParamError("mass_kg", f"must be a finite number > 0 (got {self.mass_kg})")
        if not (math.isfinite(self.gravity_mps2) and self.gravity_mps2 > 0.0):
            raise ParamError("gravity_mps2", f"must be a finite number > 0 (got {self.gravity_mps2})")
        inertia = np.array(self.inertia_kgm2, dtype=float)
        if inertia.shape != (3, 3) or not np.all(np.isfinite(inertia)):
            raise ParamError("inertia_kgm2", "must be a finite 3x3 tensor")
        if not np.allclose(inertia, inertia.T, rtol=0.0, atol=1e-15):
            raise ParamError("inertia_kgm2", "must be symmetric")
        principal = np.linalg.eigvalsh(inertia)
        if principal[0] <= 0.0:
            raise ParamError("inertia_kgm2", f"must be positive definite (principal moments {principal.tolist()})")
        # A rigid body's principal moments obey the triangle inequality.
        if principal[0] + principal[1] < principal[2] * (1.0 - 1e-9):
            raise ParamError(
                "inertia_kgm2", "principal moments violate the triangle inequality: no rigid body has them"
            )
        if not (math.isfinite(self.tail_arm_m) and self.tail_arm_m > 0.0):
            raise ParamError("tail_arm_m", f"must be a finite number > 0 (got {self.tail_arm_m})")
        if not (math.isfinite(self.torque_coeff_m) and self.torque_coeff_m >= 0.0):
            raise ParamError("torque_coeff_m", f"must be a finite number >= 0 (got {self.torque_coeff_m})")
        if not math.isfinite(self.main_rotor_offset_m):
            raise ParamError("main_rotor_offset_m", "must be finite")
        for axis, c in zip("xyz", self.drag_nspm, strict=True):
            if not (math.isfinite(c) and c >= 0.0):
                raise ParamError(f"drag_nspm.{axis}", f"must be a finite number >= 0 (got {c})")
        for axis, c in zip("xyz", self.control_point_m, strict=True):
            if not math.isfinite(c):
                raise ParamError(f"control_point_m.{axis}", "must be finite")
        # The helicopter must be able to hover inside its own limits.
        u = self.hover_input
        for j, name in enumerate(INPUT_NAMES):
            lo, hi = getattr(self.limits, name)
            if not lo < u[j] < hi:
                raise ParamError(
                    f"limits.{name}",
                    f"hover needs {u[j]:.4g}, outside the limits [{lo}, {hi}]",
                )

    @cached_property
    def inertia(self) -> np.ndarray:
        return np.array(self.inertia_kgm2, dtype=float)

    @cached_property
    def packed(self) -> np.ndarray:
        """The flat array the kernels read (layout ``HP_*``)."""
        hp = np.zeros(HP_SIZE)
        hp[HP_M] = self.mass_kg
        hp[HP_G] = self.gravity_mps2
        hp[HP_I : HP_I + 9] = self.inertia.ravel()
        hp[HP_IINV : HP_IINV + 9] = np.linalg.inv(self.inertia).ravel()
        hp[HP_LR] = self.main_rotor_offset_m
        hp[HP_LT] = self.tail_arm_m
        hp[HP_KM] = self.torque_coeff_m
        hp[HP_CD : HP_CD + 3] = self.drag_nspm
        hp[HP_D : HP_D + 3] = self.control_point_m
        hp.flags.writeable = False
        return hp

    @cached_property
    def hover_input(self) -> np.ndarray:
        """u at hover in still air, from the closed form of Eqs. (5)-(6).

        Yaw moment balance gives T_T = k_m T_M / l_t, pitch M_theta = l_r T_M,
        and the tilted rotor pair must carry the weight: |(T_M, T_T)| = m g.
        """
        ratio = self.torque_coeff_m / self.tail_arm_m
        t_main = self.mass_kg * self.gravity_mps2 / math.sqrt(1.0 + ratio * ratio)
        return np.array([0.0, self.main_rotor_offset_m * t_main, t_main, ratio * t_main])

    def perturbed(self, mass_scale: float = 1.0, inertia_scale: float = 1.0, **changes: object) -> HeliParams:
        """A copy with mass and inertia scaled (parameter uncertainty)."""
        inertia = tuple(tuple(inertia_scale * v for v in row) for row in self.inertia_kgm2)
        return dataclasses.replace(self, mass_kg=self.mass_kg * mass_scale, inertia_kgm2=inertia, **changes)
