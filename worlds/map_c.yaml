# Map C: the smallest plant. Four rooms off one corridor; the depot in the middle of the corridor.
# The short way between two rooms on the same side is the internal door, next to which a source
# sits; the cold way goes round by the corridor. So the energy-optimal allocation (each robot
# the two rooms on one side) sends both robots through a hot door again and again, while the
# allocation "each robot the two rooms at one end" stays cold.
name: C
description: Smallest plant, 4 patrol points, 2 hot internal doors
outline: [[0, 0], [20, 0], [20, 12], [0, 12]]
wall_thickness_m: 0.2
wall_height_m: 1.0
door_width_m: 1.4
walls:
  - {from: [0, 7.25], to: [20, 7.25], doors: [3.0, 17.0]}   # corridor, north side
  - {from: [0, 4.75], to: [20, 4.75], doors: [3.0, 17.0]}   # corridor, south side
  - {from: [10, 7.25], to: [10, 12], doors: [3.0]}          # NW | NE, door at y = 10.25
  - {from: [10, 0], to: [10, 4.75], doors: [1.75]}          # SW | SE, door at y = 1.75
rooms:
  corridor: {rect: [0, 4.75, 20, 7.25]}
  north_west: {rect: [0, 7.25, 10, 12]}
  north_east: {rect: [10, 7.25, 20, 12]}
  south_east: {rect: [10, 0, 20, 4.75]}
  south_west: {rect: [0, 0, 10, 4.75]}
depot: {at: [10, 6]}
patrol_points:
  p1: {at: [6, 10], room: north_west}
  p2: {at: [14, 10], room: north_east}
  p3: {at: [14, 2], room: south_east}
  p4: {at: [6, 2], room: south_west}
sources:
  - {name: valve_north, at: [10, 11.3], strength_gy_per_h_at_1m: 150, radius_m: 0.5}
  - {name: valve_south, at: [10, 0.7], strength_gy_per_h_at_1m: 150, radius_m: 0.5}
mission:
  visits_per_point: 3
  max_risk: 0.1
  min_battery_pct: 30
  inspection_s: 4
  option_time_limit_s: 120
  mission_time_limit_s: 1800
# The plant's disturbances (docs/physics.md, "Noise"): each source's output varies from mission
# to mission (5 %), each inspection takes a little more or less time (10 %).
noise:
  source_strength_spread: 0.05
  inspection_time_spread: 0.1
