"""The state vector of Eq. (5) and its named slices.

x = [p_I (3), v_I (3), phi, theta, psi, omega_B (3)]: position and velocity
in the inertial NED frame [m, m/s] (z down), Euler angles of a successive
roll-pitch-yaw rotation R_IB = Rz(psi) Ry(theta) Rx(phi) [rad], and the body
rates in the body FRD frame [rad/s]. Input u = [M_phi, M_theta, T_M, T_T]
[N m, N m, N, N].
"""

NX = 12
NU = 4

POS = slice(0, 3)
VEL = slice(3, 6)
ANG = slice(6, 9)
RATE = slice(9, 12)

I_PN, I_PE, I_PD = 0, 1, 2
I_VN, I_VE, I_VD = 3, 4, 5
I_ROLL, I_PITCH, I_YAW = 6, 7, 8
I_P, I_Q, I_R = 9, 10, 11
