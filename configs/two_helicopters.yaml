# Two helicopters for a first flight by hand (README): 1 follows a straight
# path north at 1 m/s; 2 starts 1 m and 20 deg off its slot 4 m behind.
schema: heliform/scenario/1
name: Two helicopters, l-alpha
helicopter: ikarus_eco.yaml
seed: 1
duration_s: 60
group_leader: 1
path:
  waypoints_m: [[0, 0, -10], [60, 0, -10]]
  speed_mps: 1.0
  ramp_s: 5
vehicles:
  - {sysid: 1, north_m: 0.0, east_m: 0.0, down_m: -10.0}
  - {sysid: 2, north_m: -3.2, east_m: 0.7, down_m: -10.3, yaw_deg: 20}
formation:
  schema: heliform/formation/1
  name: pair
  min_separation_m: 2.0
  helicopters:
    1: {role: leader}
    2: {scheme: l-alpha, leader: 1, l_m: 4.0, alpha_deg: 180, z_m: 0.0, yaw_deg: 0}
