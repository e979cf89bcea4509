# line6.yaml reversed behind the leader: 1 6 5 4 3 2, 4 m apart. Each
# follower turns half a turn about its new leader on the straight change,
# either way round: heliform-gcs plans it (docs/formations.md).
schema: heliform/formation/1
name: line astern 1 6 5 4 3 2, 4 m spacing
min_separation_m: 2.0
helicopters:
  1: {role: leader}
  6: {scheme: l-alpha, leader: 1, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  5: {scheme: l-alpha, leader: 6, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  4: {scheme: l-alpha, leader: 5, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  3: {scheme: l-alpha, leader: 4, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  2: {scheme: l-alpha, leader: 3, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
