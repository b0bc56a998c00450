"""The vehicle: a 6-DOF Fossen model of a BlueROV2 Heavy (and of a torpedo AUV), fixed-step RK4.

Equations of motion (Fossen 2011, *Handbook of Marine Craft Hydrodynamics and Motion Control*:
Ch. 6-7 for the 6-DOF model, Sec. 4.1 for restoring forces, Ch. 10 for currents through the
relative velocity), about the hydrodynamic centre CO, which is also the centre of gravity
(von Benzon et al. 2022 put r_g = 0 at their CO)::

    M_RB nu_dot + C_RB(nu) nu + M_A nu_r_dot + C_A(nu_r) nu_r + D(nu_r) nu_r + g(eta) = tau
    eta_dot = J(eta) nu,       nu_r = nu - nu_c,   nu_c = [R^T v_c ; 0]

- ``M_RB = diag(m, m, m, I_x, I_y, I_z)``, ``M_A = diag(X_udot .. N_rdot)`` (magnitudes).
- ``C_RB(nu) nu = [w x m v ; w x I w]`` and
  ``C_A(nu_r) nu_r = [w x A1 v_r ; v_r x A1 v_r + w x A2 w]`` (Fossen Thm 3.2 with a diagonal
  matrix: both are skew-symmetric, so they do no work; ``v_r x A1 v_r`` is the Munk moment).
- ``D(nu_r) nu_r = (D_l + D_q |nu_r|) nu_r`` per degree of freedom.
- ``g(eta)``: weight W at the CG and buoyancy B at ``r_b`` (Fossen eq. 4.6); B sits above the CG,
  so roll and pitch are metacentrically stable.
- Currents are irrotational and act through ``nu_r``; ``nu_r_dot = nu_dot - nu_c_dot`` with
  ``nu_c_dot = R^T v_c_dot - w x (R^T v_c)``.
- Thrusters: ``tau = B_alloc f`` with one column ``[d_i ; r_i x d_i]`` per thruster. A demanded
  body wrench is allocated with the pseudo-inverse ``f = B_alloc^+ tau_d``, every thruster stays
  within its own forward/reverse limit (moments get priority, as in ArduSub's mixer), and the
  T200 thrust curve maps ESC command to force.
- A PD roll/pitch hold stands in for ArduSub's attitude stabilisation (the 4-DOF demand does not
  carry it): with the published added mass the Munk moment overpowers the 1 cm metacentric
  height above ~0.33 m/s, so the bare vehicle is *not* passively stable at mission speed.

The public state (:class:`VehicleState`) is that of the *reference point* (the left camera on the
default rig), not of the CO: ``position_ned_m`` is where the reference point is and ``nu`` is its
body-frame velocity over ground. The CO sits at ``VehicleParams.centre_m`` in body coordinates.

Inputs are held constant over a step (zero-order hold): thrust, current, and the wave-like roll
and pitch disturbance moment. Roll, pitch, yaw are ZYX Euler angles; the model is singular at
pitch = +-90 deg (not approached in practice; ``cos(pitch)`` is clamped there). There is no free
surface: above depth 0 the vehicle stays fully buoyant.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from sitl.frames import R_from_rpy

Vec = NDArray[np.float64]
Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]
_Deriv = Callable[[Sequence[float], Sequence[float], Sequence[float]], list[float]]

#: Standard gravity, m/s^2.
GRAVITY_MPS2 = 9.81
#: Sea water density, kg/m^3 (the scenarios are subsea; von Benzon's tank was fresh water).
SEAWATER_DENSITY_KGPM3 = 1025.0


# ----------------------------------------------------------------------------- thrust curve


@dataclass(frozen=True, slots=True)
class ThrustCurve:
    """Static thrust of one thruster as a function of its normalised ESC command in [-1, 1].

    Outside a symmetric deadband, with ``x = (|c| - deadband) / (1 - deadband)``::

        F = +max_forward_n * (a x + (1 - a) x^2)     for c > 0
        F = -max_reverse_n * (a x + (1 - a) x^2)     for c < 0,   a = linear_share

    The defaults describe a Blue Robotics T200 at 16 V:

    - ``max_forward_n`` 51.5 N (5.25 kgf) and ``max_reverse_n`` 40.2 N (4.1 kgf) at full
      command: Blue Robotics T200 technical details, 16 V column.
    - ``deadband`` 0.1 (about 1460..1540 us of the 1100..1900 us PWM range) and
      ``linear_share`` 0.6: shape fitted by hand to the Blue Robotics "T200 Public Performance
      Data 10-20 V (September 2019)" as published in cubic fits of its 12 V sheet (forward
      ``pwm = 3.771 F^3 - 31.19 F^2 + 159.9 F + 1540``, reverse ``pwm = 7.359 F^3 + 47.59 F^2
      + 199.2 F + 1461``, F in kgf; e.g. github.com/nsk126/AUVMEC): half thrust at ~1753 us
      (curve: 0.50 of max), quarter thrust at ~1665 us (curve: 0.26). The shape is assumed to be
      the same at 16 V, scaled to that voltage's maxima.
    """

    max_forward_n: float = 51.5
    max_reverse_n: float = 40.2
    deadband: float = 0.1
    linear_share: float = 0.6

    def force_n(self, command: float) -> float:
        """Thrust (N, positive along the thruster's direction) for a command, clipped to [-1, 1]."""
        c = min(1.0, max(-1.0, command))
        mag = abs(c)
        if mag <= self.deadband:
            return 0.0
        x = (mag - self.deadband) / (1.0 - self.deadband)
        shape = self.linear_share * x + (1.0 - self.linear_share) * x * x
        return self.max_forward_n * shape if c > 0 else -self.max_reverse_n * shape

    def command_for(self, force_n: float) -> float:
        """The command that produces ``force_n`` (the inverse of :meth:`force_n`), in [-1, 1].

        Zero force maps to command 0; forces beyond the limits map to +-1.
        """
        if force_n == 0.0:
            return 0.0
        fmax = self.max_forward_n if force_n > 0 else self.max_reverse_n
        phi = min(1.0, abs(force_n) / fmax)
        a = self.linear_share
        if a >= 1.0:
            x = phi
        else:
            x = (-a + math.sqrt(a * a + 4.0 * (1.0 - a) * phi)) / (2.0 * (1.0 - a))
        c = self.deadband + (1.0 - self.deadband) * x
        return c if force_n > 0 else -c


#: Blue Robotics T200 at 16 V (see :class:`ThrustCurve`).
T200_16V = ThrustCurve()


@dataclass(frozen=True, slots=True)
class ThrusterSpec:
    """One thruster: where it is, which way positive thrust pushes, and its curve.

    :param position_m: thruster position relative to the CO, body FRD, m.
    :param direction: unit vector of positive thrust (force on the vehicle), body FRD.
    """

    position_m: Vec3
    direction: Vec3
    curve: ThrustCurve = T200_16V


def _bluerov2_heavy_thrusters() -> tuple[ThrusterSpec, ...]:
    # Geometry of von Benzon et al. 2022 (Table A1, thruster configuration): the horizontal
    # thrusters T1..T4 sit at (+-0.156, +-0.111, 0.085) m from the CO (8.5 cm *below* it, FRD)
    # and thrust at 45 deg; the vertical ones T5..T8 at (+-0.12, +-0.218, 0) m and push up (-z)
    # for a positive command. The paper writes positions as Rz(alpha_i) (0.156, 0.111, 0.085)
    # with alpha = 0, 5.05, 1.91, pi rad (rounded angles; the exact mirror images are used here)
    # and directions as Rz(beta_i) (1, -1, 0)/sqrt(2) with beta = 0, pi/2, 3pi/2, pi. (For T3,
    # 3pi/2 is the angle that makes the layout mirror-symmetric; one open re-implementation
    # reports that the printed angle is wrong.) T1 front-right thrusts forward-port, T2
    # front-left forward-starboard, T3 rear-right aft-port, T4 rear-left aft-starboard.
    s2 = 1.0 / math.sqrt(2.0)
    horiz = (
        ThrusterSpec((0.156, 0.111, 0.085), (s2, -s2, 0.0)),
        ThrusterSpec((0.156, -0.111, 0.085), (s2, s2, 0.0)),
        ThrusterSpec((-0.156, 0.111, 0.085), (-s2, -s2, 0.0)),
        ThrusterSpec((-0.156, -0.111, 0.085), (-s2, s2, 0.0)),
    )
    up = (0.0, 0.0, -1.0)
    vert = (
        ThrusterSpec((0.12, 0.218, 0.0), up),
        ThrusterSpec((0.12, -0.218, 0.0), up),
        ThrusterSpec((-0.12, 0.218, 0.0), up),
        ThrusterSpec((-0.12, -0.218, 0.0), up),
    )
    return horiz + vert


BLUEROV2_HEAVY_THRUSTERS: tuple[ThrusterSpec, ...] = _bluerov2_heavy_thrusters()


# ----------------------------------------------------------------------------- parameters


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Rigid body, hydrodynamics, restoring forces, thrusters and disturbances of one vehicle.

    Defaults: a BlueROV2 Heavy. Unless stated otherwise the numbers are von Benzon, Sorensen,
    Uth, Jouffroy, Liniger, Pedersen (2022), "An Open-Source Benchmark Simulator: Control of a
    BlueROV2 Underwater Robot", J. Mar. Sci. Eng. 10(12):1898, Table A1 (BlueROV2 Heavy); the
    paper prints added mass and damping as positive magnitudes, as stored here. (Read from two
    independent open re-implementations of that table, which agree; the PDF itself was not
    available to us.) For comparison, Wu (2018), "6-DoF Modelling and Control of a Remotely
    Operated Vehicle", Flinders University, Tables 5.2/5.3 identified the *standard* (6-thruster,
    11.5 kg) BlueROV2 in a tow tank: added mass (5.5, 12.7, 14.57, 0.12, 0.12, 0.12), linear
    damping (4.03, 6.22, 5.18, 0.07, 0.07, 0.07), quadratic damping (18.18, 21.66, 36.99, 1.55,
    1.55, 1.55); the earlier 4-DOF model of this file used those.

    Vectors over the six degrees of freedom are ordered (surge, sway, heave, roll, pitch, yaw).
    """

    name: str = "BlueROV2 Heavy"
    #: Mass in air incl. battery and ballast, kg. von Benzon Table A1: 13.5 kg (Blue Robotics
    #: lists 11.5 kg for the Heavy retrofit without battery).
    mass_kg: float = 13.5
    #: Displaced volume, m^3. von Benzon Table A1: 0.0134 m^3. With sea water this makes B - W
    #: = +2.3 N (slightly positively buoyant, as a BlueROV2 is trimmed); in von Benzon's fresh
    #: water (1000 kg/m^3, g = 9.82) the same vehicle is 1 N heavy.
    displaced_volume_m3: float = 0.0134
    water_density_kgpm3: float = SEAWATER_DENSITY_KGPM3
    gravity_mps2: float = GRAVITY_MPS2
    #: Moments of inertia about the CG, kg m^2. von Benzon Table A1: I_x 0.26, I_y 0.23,
    #: I_z 0.37 (products of inertia neglected, as there).
    inertia_kgm2: Vec3 = (0.26, 0.23, 0.37)
    #: Added mass magnitudes (-X_udot, -Y_vdot, -Z_wdot, kg; -K_pdot, -M_qdot, -N_rdot, kg m^2).
    #: von Benzon Table A1: 6.36, 7.12, 18.68, 0.189, 0.135, 0.222. Diagonal only.
    added_mass: Vec6 = (6.36, 7.12, 18.68, 0.189, 0.135, 0.222)
    #: Linear damping magnitudes (-X_u, -Y_v, -Z_w N s/m; -K_p, -M_q, -N_r N m s).
    #: von Benzon Table A1: 13.7, 0, 33.0, 0, 0.8, 0.
    damping_linear: Vec6 = (13.7, 0.0, 33.0, 0.0, 0.8, 0.0)
    #: Quadratic damping magnitudes (-X_u|u| .. N s^2/m^2; -K_p|p| .. N m s^2).
    #: von Benzon Table A1: 141.0, 217.0, 190.0, 1.19, 0.47, 1.50.
    damping_quadratic: Vec6 = (141.0, 217.0, 190.0, 1.19, 0.47, 1.5)
    #: Centre of buoyancy relative to the centre of gravity, body FRD, m (r_b - r_g).
    #: von Benzon Table A1: r_g = 0, r_b = (0, 0, -0.01): the CB is 1 cm above the CG.
    cb_from_cg_m: Vec3 = (0.0, 0.0, -0.01)
    #: The CO (= CG) in body coordinates, i.e. relative to the reference point, m. Not published
    #: (it depends on where the rig puts the reference point): estimated as the centre of the
    #: hull box below, which is the vehicle's bounding box around the default rig's left camera.
    centre_m: Vec3 = (-0.215, 0.19, 0.05)
    thrusters: tuple[ThrusterSpec, ...] = BLUEROV2_HEAVY_THRUSTERS
    #: How a demand beyond the thrusters' limits is saturated. "prioritised" (like ArduSub's
    #: mixer, which gives roll/pitch/yaw priority over the linear axes): the moment part of
    #: the allocation is kept (scaled down only if it alone cannot be met), then the force
    #: part is scaled by the largest factor that keeps every thruster within its own limits;
    #: the delivered wrench never has moments that were not asked for. "clip": each thruster
    #: is clipped to its limits independently (simple, but the clipped wrench picks up
    #: spurious moments).
    saturation: Literal["prioritised", "clip"] = "prioritised"
    #: True: the mixer inverts the thrust curve, so thrusters deliver the allocated force within
    #: their limits (like a thrust-linearised mixer). False: the command is linear in the
    #: allocated force (force / limit, as ArduSub's PWM mapping is) and the T200 curve then
    #: distorts it (deadband, quadratic-ish gain).
    thrust_linearisation: bool = True
    #: Body wrench for a normalised demand of 1 in (surge N, sway N, heave N, yaw N m); the
    #: autopilot emulator's ThrustDemand contract. A conservative share of what eight T200 can
    #: do (pure surge: ~130 N; pure heave: ~160 N up).
    demand_scale: tuple[float, float, float, float] = (80.0, 80.0, 100.0, 20.0)
    #: Hull as a box in body coordinates (min corner, max corner), metres, relative to the
    #: reference point (the left camera on the default rig). 0.47 x 0.58 x 0.34 m: Blue Robotics
    #: gives 457 x 575 x 254 mm for the Heavy; the height includes skids and camera clearance.
    hull_min_m: Vec3 = (-0.45, -0.10, -0.12)
    hull_max_m: Vec3 = (0.02, 0.48, 0.22)
    #: Roll and pitch hold (N m/rad, N m s/rad; 0 disables): a PD moment added to the demanded
    #: wrench, standing in for ArduSub's roll/pitch stabilisation, which a Heavy (6-DOF frame)
    #: runs in every stabilised mode but which the 4-DOF ThrustDemand does not carry. Needed:
    #: with the added mass above, the Munk moment (Z_wdot - Y_vdot) v^2 phi in sway and
    #: (Z_wdot - X_udot) u^2 theta in surge exceeds the 1 cm metacentric stiffness (B z_gb =
    #: 1.35 N m/rad) above ~0.33 m/s, so the passive vehicle rolls or pitches into a limit cycle.
    #: 10 N m/rad keeps it level to ~1 m/s; 3 N m s/rad damps it (zeta ~ 0.7).
    roll_pitch_hold: tuple[float, float] = (10.0, 3.0)
    #: Amplitude of a seeded wave-like roll and pitch disturbance *moment*, expressed as the
    #: quasi-static response it would produce (degrees): M = stiffness * sin(amplitude), where
    #: the stiffness is the metacentric restoring moment per radian plus the hold's.
    roll_pitch_amplitude_deg: tuple[float, float] = (3.0, 2.0)
    #: Periods of that disturbance, s.
    roll_pitch_period_s: tuple[float, float] = (7.3, 9.1)
    #: Amplitude of a slow seeded variation added to the given current, m/s (0: none). Two
    #: horizontal sinusoids, periods ``current_period_s`` and 0.382 of it, random directions.
    current_variation_mps: float = 0.0
    current_period_s: float = 600.0

    @classmethod
    def bluerov2_heavy(cls) -> VehicleParams:
        """The default profile: a BlueROV2 Heavy (8 T200, vectored)."""
        return cls()

    @classmethod
    def torpedo_auv(cls) -> VehicleParams:
        """A 1.5 m x 0.4 m x 0.25 m, ~70 kg torpedo AUV like seed 000's SINTEF/NTNU vehicle.

        Seed 000 gives only size and mass; everything else is an estimate (see comments). The
        stern thruster is a T200 at 16 V; fins and tunnel thrusters are approximated as direct
        sway and heave forces at bow and stern (so they work at zero speed, unlike real fins).
        Roll is not actuated (passively stable).
        """
        m = 70.0  # seed 000: "weight of approximately 70 kg"
        a, b, c = 0.75, 0.20, 0.125  # semi-axes of the 1.5 x 0.4 x 0.25 m hull (seed 000)
        # Inertia of a solid ellipsoid with these semi-axes (estimate): I_x = m (b^2 + c^2) / 5.
        inertia = (m * (b * b + c * c) / 5, m * (a * a + c * c) / 5, m * (a * a + b * b) / 5)
        # Added mass: Lamb's k-factors for a prolate spheroid of length/diameter ~4.7
        # (k1 ~ 0.06, k2 ~ 0.9, k' ~ 0.7; Lamb 1932, Hydrodynamics), times the displaced mass
        # (~m, the vehicle is nearly neutral); roll: 5 % of I_x (estimate, thin appendages).
        added = (0.06 * m, 0.9 * m, 0.9 * m, 0.05 * inertia[0], 0.7 * inertia[1], 0.7 * inertia[2])
        # Quadratic drag 1/2 rho Cd A: frontal pi b c = 0.079 m^2 with Cd 0.3 (bare hull plus
        # appendages); side pi a c = 0.29 m^2 and plan pi a b = 0.47 m^2 with Cd 1.0 (estimates).
        # Rotational: strip theory rho Cd H L^4 / 64 (yaw), rho Cd W L^4 / 64 (pitch), roll small.
        rho = SEAWATER_DENSITY_KGPM3
        length = 2 * a
        quad = (
            0.5 * rho * 0.3 * math.pi * b * c,
            0.5 * rho * 1.0 * math.pi * a * c,
            0.5 * rho * 1.0 * math.pi * a * b,
            0.5,
            rho * 1.0 * 2 * b * length**4 / 64,
            rho * 1.0 * 2 * c * length**4 / 64,
        )
        # Linear damping: a tenth of the quadratic term's slope at 1 m/s (estimate: keeps the
        # model damped at low speed, as skin friction does).
        lin = tuple(0.1 * q for q in quad)
        direct = ThrustCurve(max_forward_n=30.0, max_reverse_n=30.0, deadband=0.0, linear_share=1.0)
        thrusters = (
            ThrusterSpec((-a, 0.0, 0.0), (1.0, 0.0, 0.0)),  # stern thruster, T200 at 16 V
            ThrusterSpec((0.5, 0.0, 0.0), (0.0, 1.0, 0.0), direct),  # bow sway (fin / tunnel)
            ThrusterSpec((-0.5, 0.0, 0.0), (0.0, 1.0, 0.0), direct),  # stern sway
            ThrusterSpec((0.5, 0.0, 0.0), (0.0, 0.0, 1.0), direct),  # bow heave
            ThrusterSpec((-0.5, 0.0, 0.0), (0.0, 0.0, 1.0), direct),  # stern heave
        )
        return cls(
            name="torpedo AUV",
            mass_kg=m,
            # Trimmed 0.5 % positively buoyant (estimate, a common AUV trim).
            displaced_volume_m3=1.005 * m / rho,
            inertia_kgm2=inertia,
            added_mass=added,
            damping_linear=(lin[0], lin[1], lin[2], lin[3], lin[4], lin[5]),
            damping_quadratic=quad,
            # CB 2 cm above the CG (estimate; a torpedo keeps its batteries low).
            cb_from_cg_m=(0.0, 0.0, -0.02),
            # Reference point: the left camera near the bow, 10 cm to port of the centreline
            # (seed 000: origin in the left camera; exact mount not given).
            centre_m=(-0.70, 0.10, 0.0),
            thrusters=thrusters,
            hull_min_m=(-1.45, -0.10, -0.125),
            hull_max_m=(0.05, 0.30, 0.125),
            # Longer, heavier hull: slower wave-like motion.
            roll_pitch_period_s=(9.0, 12.0),
            # The Munk pitch moment (Z_wdot - X_udot) u^2 = 59 N m/rad at 1 m/s (real torpedoes
            # are statically unstable and rely on fins/control); roll is not actuated here.
            roll_pitch_hold=(150.0, 60.0),
        )


@dataclass(slots=True)
class VehicleState:
    """Ground truth of the reference point: NED position, ZYX attitude and body velocities.

    ``nu`` is the body-frame (FRD) velocity of the reference point over ground,
    ``[u, v, w, p, q, r]`` (m/s, rad/s). ``roll_rate_radps`` and ``pitch_rate_radps`` mirror the
    body rates p and q after each step.
    """

    t_s: float = 0.0
    position_ned_m: Vec = field(default_factory=lambda: np.zeros(3))
    roll_rad: float = 0.0
    pitch_rad: float = 0.0
    yaw_rad: float = 0.0
    nu: Vec = field(default_factory=lambda: np.zeros(6))
    roll_rate_radps: float = 0.0
    pitch_rate_radps: float = 0.0

    @property
    def R_world_body(self) -> Vec:
        return R_from_rpy(self.roll_rad, self.pitch_rad, self.yaw_rad)


# ----------------------------------------------------------------------------- the model


def _fit(base: Vec, extra: Vec, lo: Vec, hi: Vec) -> float:
    """The largest s in [0, 1] with lo <= base + s * extra <= hi (given lo <= base <= hi)."""
    s = 1.0
    rows = zip(base.tolist(), extra.tolist(), lo.tolist(), hi.tolist(), strict=True)
    for b, e, lo_i, hi_i in rows:
        if e > 0.0:
            s = min(s, (hi_i - b) / e)
        elif e < 0.0:
            s = min(s, (lo_i - b) / e)
    return max(0.0, s)


class Vehicle:
    """Integrates the vehicle with fixed-step RK4.

    :param params: the vehicle's parameters.
    :param state: the initial state (modified in place by :meth:`step`; it may be edited between
        steps, e.g. to place the vehicle).
    :param rng: seeds the phases of the roll/pitch disturbance and of the current variation.
    :raises ValueError: if the thruster geometry cannot produce the demanded degrees of freedom.
    """

    def __init__(self, params: VehicleParams, state: VehicleState, rng: np.random.Generator):
        self.params = params
        self.state = state
        lo, hi = np.array(params.hull_min_m), np.array(params.hull_max_m)
        xs, ys = np.linspace(lo[0], hi[0], 4), np.linspace(lo[1], hi[1], 4)
        #: Corners and bottom-face samples of the hull box in body (n, 3): fixed.
        self._hull_body_m = np.array([[x, y, z] for x in xs for y in ys for z in (lo[2], hi[2])])
        p = params
        # Fixed consumption of the generator, whatever the parameters: seeded determinism.
        draws = rng.uniform(0.0, 2.0 * math.pi, size=6)
        self._rp_phase = (float(draws[0]), float(draws[1]))
        self._cur_phase = (float(draws[2]), float(draws[3]))
        self._cur_dir = (float(draws[4]), float(draws[5]))

        self.weight_n = p.mass_kg * p.gravity_mps2
        self.buoyancy_n = p.water_density_kgpm3 * p.gravity_mps2 * p.displaced_volume_m3
        xb, yb, zb = p.cb_from_cg_m
        # Metacentric restoring moment per radian of roll and of pitch (Fossen eq. 4.6, r_g = 0).
        self.roll_stiffness_nm = -zb * self.buoyancy_n
        self.pitch_stiffness_nm = -zb * self.buoyancy_n
        self._hold_k, self._hold_d = p.roll_pitch_hold
        amp_r, amp_p = (math.radians(a) for a in p.roll_pitch_amplitude_deg)
        self._dist_amp = (
            max(0.0, self.roll_stiffness_nm + self._hold_k) * math.sin(amp_r),
            max(0.0, self.pitch_stiffness_nm + self._hold_k) * math.sin(amp_p),
        )
        self._dist_w = tuple(2.0 * math.pi / t for t in p.roll_pitch_period_s)

        # Allocation: 6 x N, column i = [d_i ; r_i x d_i] (moments about the CO).
        cols = []
        for th in p.thrusters:
            d = np.asarray(th.direction, dtype=np.float64)
            d = d / np.linalg.norm(d)
            r = np.asarray(th.position_m, dtype=np.float64)
            cols.append(np.concatenate([d, np.cross(r, d)]))
        self._B: Vec = np.array(cols).T
        self._B.setflags(write=False)
        self._B_pinv: Vec = np.asarray(np.linalg.pinv(self._B), dtype=np.float64)
        self._f_hi = np.array([th.curve.max_forward_n for th in p.thrusters])
        self._f_lo = -np.array([th.curve.max_reverse_n for th in p.thrusters])
        # The nominal 4-DOF demand must be producible (roll/pitch may be unactuated).
        for axis in (0, 1, 2, 5):
            e = np.zeros(6)
            e[axis] = 1.0
            if np.linalg.norm(self._B @ (self._B_pinv @ e) - e) > 1e-6:
                raise ValueError(f"{p.name}: thrusters cannot produce degree of freedom {axis}")
        self._scale = np.array(p.demand_scale, dtype=np.float64)

        self.thruster_forces_n: Vec = np.zeros(len(p.thrusters))
        """Force of each thruster during the last step, N (positive along its direction)."""
        self.wrench_n: Vec = np.zeros(6)
        """Body wrench the thrusters produced during the last step (N, N m about the CO)."""
        self.current_ned_mps: Vec = np.zeros(3)
        """The total current (given plus variation) during the last step, NED, m/s."""
        self._deriv = self._make_deriv()

    # ------------------------------------------------------------------ allocation

    @property
    def allocation_matrix(self) -> Vec:
        """The 6 x N thruster allocation matrix (read-only): wrench about the CO = B @ forces."""
        return self._B

    def demand_wrench(self, demand: ArrayLike) -> Vec:
        """Body wrench (N, N m) for a normalised (surge, sway, heave, yaw) demand.

        Each component is clipped to [-1, 1] and scaled by ``demand_scale``; roll and pitch
        moments are zero (the vehicle is passively stable in roll and pitch).

        :raises ValueError: if ``demand`` is not four finite numbers.
        """
        d = np.asarray(demand, dtype=np.float64)
        if d.shape != (4,) or not np.all(np.isfinite(d)):
            raise ValueError(f"demand must be 4 finite numbers, got {d!r}")
        c = np.clip(d, -1.0, 1.0) * self._scale
        return np.array([c[0], c[1], c[2], 0.0, 0.0, c[3]])

    def allocate(self, wrench_n: ArrayLike) -> Vec:
        """Thruster forces (N) for a demanded body wrench: pseudo-inverse allocation, then
        saturation to each thruster's own forward/reverse limit (``VehicleParams.saturation``).
        Within the limits the forces reproduce the wrench exactly.

        :raises ValueError: if ``wrench_n`` is not six finite numbers.
        """
        w = np.asarray(wrench_n, dtype=np.float64)
        if w.shape != (6,) or not np.all(np.isfinite(w)):
            raise ValueError(f"wrench must be 6 finite numbers, got {w!r}")
        lo, hi = self._f_lo, self._f_hi
        f: Vec = self._B_pinv @ w
        if self.params.saturation == "clip" or bool(np.all((f >= lo) & (f <= hi))):
            clipped: Vec = np.clip(f, lo, hi)
            return clipped
        f_m = self._B_pinv[:, 3:] @ w[3:]
        f_f = self._B_pinv[:, :3] @ w[:3]
        f_m = f_m * _fit(np.zeros_like(f_m), f_m, lo, hi)
        out: Vec = np.clip(f_m + _fit(f_m, f_f, lo, hi) * f_f, lo, hi)
        return out

    def _delivered(self, forces_n: Vec) -> Vec:
        """What the thrusters deliver for allocated (saturated) forces, through the curve."""
        if self.params.thrust_linearisation:
            # The mixer inverts the curve: commands reproduce the allocated forces exactly.
            return forces_n
        out = np.empty_like(forces_n)
        for i, (f, th) in enumerate(zip(forces_n, self.params.thrusters, strict=True)):
            lim = th.curve.max_forward_n if f > 0 else th.curve.max_reverse_n
            out[i] = th.curve.force_n(float(f) / lim)
        return out

    @property
    def thruster_commands(self) -> Vec:
        """Normalised ESC command of each thruster during the last step, in [-1, 1]."""
        f = self.thruster_forces_n
        return np.array(
            [th.curve.command_for(float(x)) for x, th in zip(f, self.params.thrusters, strict=True)]
        )

    # ------------------------------------------------------------------ environment

    def current_at(self, t_s: float, current_ned_mps: ArrayLike) -> tuple[Vec, Vec]:
        """Total current and its time derivative at ``t_s``, NED (m/s, m/s^2): the given current
        plus the seeded slow variation."""
        c = np.array(current_ned_mps, dtype=np.float64).reshape(3)
        dc = np.zeros(3)
        amp = self.params.current_variation_mps
        if amp > 0.0:
            period = self.params.current_period_s
            for per, phase, direction in zip(
                (period, 0.382 * period), self._cur_phase, self._cur_dir, strict=True
            ):
                w = 2.0 * math.pi / per
                a = 0.5 * amp  # two components: the sum never exceeds amp
                s, co = math.sin(w * t_s + phase), math.cos(w * t_s + phase)
                ux, uy = math.cos(direction), math.sin(direction)
                c[0] += a * ux * s
                c[1] += a * uy * s
                dc[0] += a * ux * w * co
                dc[1] += a * uy * w * co
        return c, dc

    def disturbance_moment_nm(self, t_s: float) -> tuple[float, float]:
        """The wave-like roll and pitch disturbance moments at ``t_s``, N m."""
        (ar, ap), (wr, wp) = self._dist_amp, self._dist_w
        return (
            ar * math.sin(wr * t_s + self._rp_phase[0]),
            ap * math.sin(wp * t_s + self._rp_phase[1]),
        )

    # ------------------------------------------------------------------ dynamics

    def _make_deriv(self) -> _Deriv:
        """Build the right-hand side as a closure over plain floats (numpy is slow on 6-vectors)."""
        p = self.params
        m = p.mass_kg
        ix, iy, iz = p.inertia_kgm2
        xa, ya, za, ka, ma, na = p.added_mass
        dl = p.damping_linear
        dq = p.damping_quadratic
        inv = tuple(1.0 / v for v in (m + xa, m + ya, m + za, ix + ka, iy + ma, iz + na))
        mx_i, my_i, mz_i, mk_i, mm_i, mn_i = inv
        itx, ity, itz = ix + ka, iy + ma, iz + na
        W, B = self.weight_n, self.buoyancy_n
        WB = W - B
        xb, yb, zb = p.cb_from_cg_m
        xbB, ybB, zbB = xb * B, yb * B, zb * B
        dl0, dl1, dl2, dl3, dl4, dl5 = dl
        dq0, dq1, dq2, dq3, dq4, dq5 = dq
        sin, cos = math.sin, math.cos

        def deriv(
            s: Sequence[float], tau: Sequence[float], cur: Sequence[float]
        ) -> list[float]:
            phi, th, psi, u, v, w, pr, q, r = s[3], s[4], s[5], s[6], s[7], s[8], s[9], s[10], s[11]
            cph, sph, cth, sth, cps, sps = cos(phi), sin(phi), cos(th), sin(th), cos(psi), sin(psi)
            r11 = cps * cth
            r12 = cps * sth * sph - sps * cph
            r13 = cps * sth * cph + sps * sph
            r21 = sps * cth
            r22 = sps * sth * sph + cps * cph
            r23 = sps * sth * cph - cps * sph
            r31 = -sth
            r32 = cth * sph
            r33 = cth * cph
            if abs(cth) < 1e-6:  # Euler singularity at pitch +-90 deg
                cth = math.copysign(1e-6, cth)
            t1 = q * sph + r * cph
            # Current in body axes, and its body-frame rate (R^T c_dot - w x c).
            cn, ce, cd, cnd, ced, cdd = cur
            uc = r11 * cn + r21 * ce + r31 * cd
            vc = r12 * cn + r22 * ce + r32 * cd
            wc = r13 * cn + r23 * ce + r33 * cd
            ucd = r11 * cnd + r21 * ced + r31 * cdd - (q * wc - r * vc)
            vcd = r12 * cnd + r22 * ced + r32 * cdd - (r * uc - pr * wc)
            wcd = r13 * cnd + r23 * ced + r33 * cdd - (pr * vc - q * uc)
            ur, vr, wr = u - uc, v - vc, w - wc
            # Coriolis and centripetal: w x (m v + A1 v_r); v_r x A1 v_r + w x (I + A2) w.
            ax, ay, az = xa * ur, ya * vr, za * wr
            hx, hy, hz = m * u + ax, m * v + ay, m * w + az
            jx, jy, jz = itx * pr, ity * q, itz * r
            # Restoring forces g(eta), Fossen eq. 4.6 with r_g = 0.
            g1 = WB * sth
            g2 = -WB * cth * sph
            g3 = -WB * cth * cph
            g4 = ybB * cth * cph - zbB * cth * sph
            g5 = -zbB * sth - xbB * cth * cph
            g6 = xbB * cth * sph + ybB * sth
            return [
                r11 * u + r12 * v + r13 * w,
                r21 * u + r22 * v + r23 * w,
                r31 * u + r32 * v + r33 * w,
                pr + t1 * sth / cth,
                q * cph - r * sph,
                t1 / cth,
                (tau[0] - (q * hz - r * hy) - (dl0 + dq0 * abs(ur)) * ur - g1 + xa * ucd) * mx_i,
                (tau[1] - (r * hx - pr * hz) - (dl1 + dq1 * abs(vr)) * vr - g2 + ya * vcd) * my_i,
                (tau[2] - (pr * hy - q * hx) - (dl2 + dq2 * abs(wr)) * wr - g3 + za * wcd) * mz_i,
                (tau[3] - (vr * az - wr * ay + q * jz - r * jy) - (dl3 + dq3 * abs(pr)) * pr - g4)
                * mk_i,
                (tau[4] - (wr * ax - ur * az + r * jx - pr * jz) - (dl4 + dq4 * abs(q)) * q - g5)
                * mm_i,
                (tau[5] - (ur * ay - vr * ax + pr * jy - q * jx) - (dl5 + dq5 * abs(r)) * r - g6)
                * mn_i,
            ]

        return deriv

    def _co_state(self) -> list[float]:
        """The internal state (CO position, Euler angles, CO body velocities) from ``state``."""
        st = self.state
        nu = np.asarray(st.nu, dtype=np.float64)
        if nu.shape != (6,):
            raise ValueError(f"state.nu must be [u v w p q r], got shape {nu.shape}")
        R = st.R_world_body
        cx, cy, cz = self.params.centre_m
        pos = np.asarray(st.position_ned_m, dtype=np.float64) + R @ np.array([cx, cy, cz])
        u, v, w, p, q, r = (float(x) for x in nu)
        return [
            float(pos[0]),
            float(pos[1]),
            float(pos[2]),
            st.roll_rad,
            st.pitch_rad,
            st.yaw_rad,
            u + q * cz - r * cy,
            v + r * cx - p * cz,
            w + p * cy - q * cx,
            p,
            q,
            r,
        ]

    def step(
        self,
        dt_s: float,
        demand: ArrayLike | None,
        current_ned_mps: ArrayLike,
        *,
        wrench_n: ArrayLike | None = None,
    ) -> None:
        """Advance by ``dt_s``.

        :param dt_s: step, s (> 0).
        :param demand: normalised thrust demand (surge, sway, heave, yaw), each in [-1, 1]
            (clipped), scaled by ``demand_scale``; ignored when ``wrench_n`` is given.
        :param current_ned_mps: water current (north, east, down), m/s; the seeded variation
            is added to it.
        :param wrench_n: a full demanded body wrench (X, Y, Z N; K, M, N N m about the CO)
            instead of ``demand``; it is allocated and saturated the same way. The roll/pitch
            hold, if enabled, is added to either.
        :raises ValueError: for a non-positive step, a malformed demand, wrench or state, or
            neither a demand nor a wrench.
        """
        if not dt_s > 0.0:
            raise ValueError(f"dt_s must be positive, got {dt_s}")
        st = self.state
        t0 = st.t_s
        if wrench_n is not None:
            wanted = np.array(wrench_n, dtype=np.float64)
        elif demand is not None:
            wanted = self.demand_wrench(demand)
        else:
            raise ValueError("give a demand or a wrench")
        if self._hold_k or self._hold_d:
            if wanted.shape == (6,) and np.shape(st.nu) == (6,):
                wanted[3] -= self._hold_k * st.roll_rad + self._hold_d * float(st.nu[3])
                wanted[4] -= self._hold_k * st.pitch_rad + self._hold_d * float(st.nu[4])
        forces = self._delivered(self.allocate(wanted))
        self.thruster_forces_n = forces
        self.wrench_n = self._B @ forces
        tau = [float(x) for x in self.wrench_n]
        mk, mm = self.disturbance_moment_nm(t0)
        tau[3] += mk
        tau[4] += mm
        c, dc = self.current_at(t0, current_ned_mps)
        self.current_ned_mps = c
        cur = (float(c[0]), float(c[1]), float(c[2]), float(dc[0]), float(dc[1]), float(dc[2]))

        s0 = self._co_state()
        f = self._deriv
        h, h2 = dt_s, 0.5 * dt_s
        k1 = f(s0, tau, cur)
        k2 = f([a + h2 * b for a, b in zip(s0, k1, strict=True)], tau, cur)
        k3 = f([a + h2 * b for a, b in zip(s0, k2, strict=True)], tau, cur)
        k4 = f([a + h * b for a, b in zip(s0, k3, strict=True)], tau, cur)
        h6 = dt_s / 6.0
        s1 = [
            a + h6 * (b1 + 2.0 * b2 + 2.0 * b3 + b4)
            for a, b1, b2, b3, b4 in zip(s0, k1, k2, k3, k4, strict=True)
        ]
        self._store(s1, t0 + dt_s)

    def _store(self, s: list[float], t_s: float) -> None:
        """Write an internal (CO) state back to ``state`` as the reference point's."""
        st = self.state
        st.roll_rad = math.remainder(s[3], 2.0 * math.pi)
        st.pitch_rad = s[4]
        st.yaw_rad = math.remainder(s[5], 2.0 * math.pi)
        R = st.R_world_body
        cx, cy, cz = self.params.centre_m
        st.position_ned_m = np.array(s[0:3]) - R @ np.array([cx, cy, cz])
        p, q, r = s[9], s[10], s[11]
        st.nu = np.array(
            [s[6] - (q * cz - r * cy), s[7] - (r * cx - p * cz), s[8] - (p * cy - q * cx), p, q, r]
        )
        st.roll_rate_radps = p
        st.pitch_rate_radps = q
        st.t_s = t_s

    def centre_state(self) -> tuple[Vec, Vec]:
        """Position (NED, m) and body velocity ``[u v w p q r]`` of the CO (= CG), where an
        autopilot near the vehicle's centre would estimate them; ``state`` holds the reference
        point's.

        :raises ValueError: if ``state.nu`` is not a 6-vector.
        """
        s = self._co_state()
        return np.array(s[0:3]), np.array(s[6:12])

    # ------------------------------------------------------------------ diagnostics

    def total_energy_j(self) -> float:
        """Kinetic (rigid body, and added mass with the last step's current) plus potential
        energy of weight and buoyancy (relative to the CG at depth 0), J."""
        s = self._co_state()
        p = self.params
        m = p.mass_kg
        R = self.state.R_world_body
        c_body = R.T @ self.current_ned_mps
        u, v, w, pr, q, r = s[6:12]
        ur, vr, wr = u - c_body[0], v - c_body[1], w - c_body[2]
        xa, ya, za, ka, ma, na = p.added_mass
        ix, iy, iz = p.inertia_kgm2
        kinetic = 0.5 * (
            m * (u * u + v * v + w * w)
            + xa * ur * ur
            + ya * vr * vr
            + za * wr * wr
            + (ix + ka) * pr * pr
            + (iy + ma) * q * q
            + (iz + na) * r * r
        )
        z_cb_offset = float(R[2] @ np.asarray(p.cb_from_cg_m))
        potential = -self.weight_n * s[2] + self.buoyancy_n * (s[2] + z_cb_offset)
        return float(kinetic + potential)

    def hull_points_world(self) -> Vec:
        """Corners and bottom-face samples of the hull box in world NED, shape (n, 3)."""
        out: Vec = self._hull_body_m @ self.state.R_world_body.T + self.state.position_ned_m
        return out
