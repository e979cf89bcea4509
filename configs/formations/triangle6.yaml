# The paper's triangle (Fig. 4): 1 at the front, 2 and 3 behind it, 4, 5 and
# 6 in the third row; 5 holds an l-l link to 2 and 3, everyone else an
# l-alpha link. Units a person reads: metres and degrees; alpha is measured
# in the leader's heading frame (0 deg ahead, +90 deg to its right), beta is
# the signed angle of Eq. (16) (+90 deg: level with the leaders' line, on the
# side of down x (leader 1 -> leader 2), i.e. behind 2->3 when 3 is right of 2).
schema: heliform/formation/1
name: triangle of six, 4 m spacing
min_separation_m: 2.0
helicopters:
  1: {role: leader}
  2: {scheme: l-alpha, leader: 1, l_m: 4.0, alpha_deg: -150, z_m: 0.0, yaw_deg: 0}
  3: {scheme: l-alpha, leader: 1, l_m: 4.0, alpha_deg: 150, z_m: 0.0, yaw_deg: 0}
  4: {scheme: l-alpha, leader: 2, l_m: 4.0, alpha_deg: -150, z_m: 0.0, yaw_deg: 0}
  5: {scheme: l-l, leaders: [2, 3], l1_m: 4.0, l2_m: 4.0, beta_deg: 90, yaw_deg: 0}
  6: {scheme: l-alpha, leader: 3, l_m: 4.0, alpha_deg: 150, z_m: 0.0, yaw_deg: 0}
