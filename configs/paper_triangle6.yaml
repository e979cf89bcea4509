# The paper's Section V scenario: six helicopters in a triangular mesh of
# l-alpha and l-l links, the leader flying a path at the front, 20% parameter
# uncertainty and a wind gust between 20 s and 30 s on the followers, 100 s.
#
# What the paper does not give is chosen here and marked "chosen": the path,
# the spacing, the initial errors and the size of the gust.
schema: heliform/scenario/1
name: Paper triangle, six helicopters (Saffarian & Fahimi, Section V)
helicopter: ikarus_eco.yaml   # relative to this file
seed: 1
duration_s: 100
control_rate_hz: 100

# Home of the local NED frame (for GLOBAL_POSITION_INT): the University of
# Alberta, where the paper was written (chosen).
home: {lat_deg: 53.5232, lon_deg: -113.5263, alt_m: 668.0}

group_leader: 1
formation: formations/triangle6.yaml

# The virtual leader the group leader tracks (chosen): north, a right turn,
# east and a gentle climb, 1.5 m/s cruise reached in 5 s from rest.
path:
  waypoints_m: [[0, 0, -10], [60, 0, -10], [60, 60, -12]]
  speed_mps: 1.5
  corner_radius_m: 15
  ramp_s: 5

# "starting at rest with an initial formation error" (Section V): at rest in
# the air, each follower about 1 m and up to 20 deg off its slot (chosen);
# the slots are 4 m apart (formations/triangle6.yaml).
vehicles:
  - {sysid: 1, north_m: 0.0,   east_m: 0.0,  down_m: -10.0, yaw_deg: 0}
  - {sysid: 2, north_m: -2.8,  east_m: -2.6, down_m: -10.5, yaw_deg: 15}
  - {sysid: 3, north_m: -4.0,  east_m: 2.7,  down_m: -9.6,  yaw_deg: -10}
  - {sysid: 4, north_m: -6.2,  east_m: -4.8, down_m: -10.4, yaw_deg: 20}
  - {sysid: 5, north_m: -7.8,  east_m: 0.5,  down_m: -10.3, yaw_deg: -15}
  - {sysid: 6, north_m: -6.5,  east_m: 4.9,  down_m: -9.5,  yaw_deg: 10}

# "20% parameter uncertainty" on all members but the leader: each follower's
# mass, its inertia tensor and its drag are scaled by three factors drawn
# uniformly from [0.8, 1.2] with the seed above (one factor for the whole
# tensor keeps it a rigid body's).
uncertainty: {leader_pct: 0, followers_pct: 20}

wind:
  # The gust of Section V, 20 s to 30 s on the followers; 1 N from the west
  # (7% of the weight; chosen), raised-cosine ramps of 1 s.
  gust: {start_s: 20, end_s: 30, force_n: [0.0, 1.0, 0.0], ramp_s: 1.0, targets: followers}
  # Light turbulence on everyone (chosen): 0.1 N standard deviation, 2 s correlation.
  turbulence: {std_n: 0.1, time_constant_s: 2.0, targets: all}

# What `heliform-gcs campaign` varies beyond the seed (which draws the
# uncertainty and the turbulence): each start moved by up to 0.3 m along
# north, east and down and turned by up to 5 deg (chosen); errors count from
# 10 s on, when the initial formation error has converged. A single flight
# (`heliform-gcs fly`) starts where the vehicles above say.
campaign: {start_offset_m: 0.3, start_yaw_deg: 5, settle_s: 10}
