# Six in a line astern, 4 m apart, in another order than line6.yaml:
# 1 2 4 5 6 3. From the triangle (triangle6.yaml) the straight change flies
# 3 through the second row (0.2 m); heliform-gcs plans it instead
# (docs/formations.md).
schema: heliform/formation/1
name: line astern 1 2 4 5 6 3, 4 m spacing
min_separation_m: 2.0
helicopters:
  1: {role: leader}
  2: {scheme: l-alpha, leader: 1, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  4: {scheme: l-alpha, leader: 2, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  5: {scheme: l-alpha, leader: 4, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  6: {scheme: l-alpha, leader: 5, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  3: {scheme: l-alpha, leader: 6, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
