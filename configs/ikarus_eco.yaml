# Ikarus ECO electric model helicopter: the prediction model of every
# companion and the nominal plant of the simulator.
#
# The paper cites its parameters to a reference ([22]) that is not
# reproduced, and no public source with them was found.
# These are documented estimates for a ~1.4 kg electric helicopter of the
# ECO's class (rotor diameter ~1 m), scaled from the X-Cell 60 model of
# Gavrilets, Mettler & Feron (2001) by mass and rotor size. docs/model.md
# says how each enters Eqs. (1)-(6).
schema: heliform/heli-params/1
name: Ikarus ECO (estimate)

# All-up mass with flight battery; Ikarus ECO 8/Piccolo-class electric
# helicopters weigh 1.3-1.5 kg (a scaled estimate).
mass_kg: 1.4
gravity_mps2: 9.81

# Inertia tensor about the centre of gravity, body FRD axes [kg m^2].
# X-Cell 60 (Ixx 0.18, Iyy 0.34, Izz 0.28 at 8.2 kg) scaled by
# mass x length^2 to 1.4 kg and a ~0.55 m rotor radius.
inertia_kgm2: {xx: 0.0095, yy: 0.018, zz: 0.015, xy: 0.0, xz: 0.0, yz: 0.0}

# l_r of Eq. (6): moment arm of the main-rotor thrust in pitch; the hub of
# a trimmed model helicopter sits a few centimetres from the CG (<= 0.1 m);
# 0.03 m.
main_rotor_offset_m: 0.03

# l_t of Eq. (6): CG to tail-rotor hub, ~0.5 m on a 1 m rotor helicopter.
tail_arm_m: 0.5

# k_m of Eq. (6): main-rotor reaction torque per newton of thrust [m]
# (torque = k_m T_M). 0.03 m gives a hover tail thrust of ~0.8 N, the
# magnitude expected for this class.
torque_coeff_m: 0.03

# Linear body drag f_dB = -C v_B [N s/m]: fuselage drag 0.5 rho Cd A v^2 with
# A ~ 0.02 m^2 (side ~0.03 m^2, rotor disc vertical ~0.05 m^2), linearized at
# ~3 m/s.
drag_nspm: {x: 0.05, y: 0.08, z: 0.15}

# Control point d of Eq. (8), body frame from the CG [m]: on the main-rotor
# axis ("the helicopter's main axis", Section III-A) at the rotor hub, 0.2 m
# above the CG. Above, not below: rolling towards a target then moves the
# point the same way the tilted thrust will (docs/tuning.md).
control_point_m: {x: 0.0, y: 0.0, z: -0.2}

# Actuator limits [min, max] in the order of u. Hover needs T_M = 13.7 N,
# T_T = 0.82 N, M_theta = 0.41 N m. A trainer helicopter of this class has a
# thrust-to-weight ratio of ~1.8 (25 N); the flybarred head's cyclic
# authority ~ +-1.5 N m (roll and pitch accelerations of ~160 / 80 rad/s^2);
# the tail rotor +-4 N (5x its hover thrust).
limits:
  roll_moment_nm: [-1.5, 1.5]
  pitch_moment_nm: [-1.5, 1.5]
  main_thrust_n: [0.0, 25.0]
  tail_thrust_n: [-4.0, 4.0]
