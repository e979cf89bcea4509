# Four scheduled changes of the paper's six, each one whose straight change
# would bring two helicopters together (docs/formations.md): the ground
# station plans every one before the flight (a reassignment of slots or
# height layers) and the companions take the planned roles at their
# simulated times, so a rerun flies the same steps.
schema: heliform/scenario/1
name: Scheduled formation changes, six helicopters
helicopter: ikarus_eco.yaml
seed: 1
duration_s: 92
control_rate_hz: 100
group_leader: 1
formation: formations/triangle6.yaml

# A straight path north at 1.5 m/s (the changes, not a turn, are the point).
path:
  waypoints_m: [[0, 0, -10], [200, 0, -10]]
  speed_mps: 1.5
  ramp_s: 5

# The paper's start (configs/paper_triangle6.yaml): near the triangle's slots.
vehicles:
  - {sysid: 1, north_m: 0.0,   east_m: 0.0,  down_m: -10.0, yaw_deg: 0}
  - {sysid: 2, north_m: -2.8,  east_m: -2.6, down_m: -10.5, yaw_deg: 15}
  - {sysid: 3, north_m: -4.0,  east_m: 2.7,  down_m: -9.6,  yaw_deg: -10}
  - {sysid: 4, north_m: -6.2,  east_m: -4.8, down_m: -10.4, yaw_deg: 20}
  - {sysid: 5, north_m: -7.8,  east_m: 0.5,  down_m: -10.3, yaw_deg: -15}
  - {sysid: 6, north_m: -6.5,  east_m: 4.9,  down_m: -9.5,  yaw_deg: 10}

schedule:
  # The triangle into a line in another order: slots reassigned.
  - {at_s: 15, formation: formations/line6_mixed.yaml, transition_s: 10}
  # The line reversed behind the leader, every helicopter to the slot the
  # file gives it: height layers.
  - {at_s: 35, formation: formations/line6_reversed.yaml, transition_s: 12, keep_order: true}
  # Into the V, then its arms swapped, helicopters kept to their files' slots.
  - {at_s: 55, formation: formations/v6.yaml, transition_s: 10}
  - {at_s: 72, formation: formations/v6_swapped.yaml, transition_s: 10, keep_order: true}

uncertainty: {leader_pct: 0, followers_pct: 20}
wind:
  turbulence: {std_n: 0.1, time_constant_s: 2.0, targets: all}
