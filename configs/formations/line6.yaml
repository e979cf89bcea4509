# Six in a line astern (a column), 4 m apart behind the leader: 1 2 3 4 5 6,
# each following the one ahead. From the triangle (triangle6.yaml) this order
# is reached without any two helicopters closer than their 4 m spacing on
# the way (heliform-gcs reconfigure checks the plan; other orders pass at
# 2.5 m or collide).
schema: heliform/formation/1
name: line astern, 4 m spacing
min_separation_m: 2.0
helicopters:
  1: {role: leader}
  2: {scheme: l-alpha, leader: 1, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  3: {scheme: l-alpha, leader: 2, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  4: {scheme: l-alpha, leader: 3, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  5: {scheme: l-alpha, leader: 4, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
  6: {scheme: l-alpha, leader: 5, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
