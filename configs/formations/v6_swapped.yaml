# v6.yaml with its arms swapped: 2 and 4 on the right, 3, 6 and 5 on the
# left. On the straight change 2 and 3 meet behind the leader (0 m):
# heliform-gcs plans it (docs/formations.md).
schema: heliform/formation/1
name: V, arms swapped, 4 m spacing
min_separation_m: 2.0
helicopters:
  1: {role: leader}
  2: {scheme: l-alpha, leader: 1, l_m: 4.0, alpha_deg: 135, z_m: 0.0, yaw_deg: 0}
  3: {scheme: l-alpha, leader: 1, l_m: 4.0, alpha_deg: -135, z_m: 0.0, yaw_deg: 0}
  4: {scheme: l-alpha, leader: 2, l_m: 4.0, alpha_deg: 135, z_m: 0.0, yaw_deg: 0}
  6: {scheme: l-alpha, leader: 3, l_m: 4.0, alpha_deg: -135, z_m: 0.0, yaw_deg: 0}
  5: {scheme: l-l, leaders: [4, 2], l1_m: 4.0, l2_m: 6.4, beta_deg: 90, yaw_deg: 0}
