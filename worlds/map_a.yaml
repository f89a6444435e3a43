# Map A: slightly larger than C, with the same structure and six patrol points. Four rooms off
# one corridor; the short way between the two north rooms, and between the two south rooms, is
# an internal door beside a source, the cold way goes round by the corridor's end doors. The
# energy-optimal allocation (each robot one side: p1-p3 north, p4-p6 south) chains the hot
# doors and breaks the team's bound; each robot serving one end of the plant stays cold.
name: A
description: Four rooms, 6 patrol points, 2 hot internal doors
outline: [[0, 0], [24, 0], [24, 14], [0, 14]]
wall_thickness_m: 0.2
wall_height_m: 1.0
door_width_m: 1.4
walls:
  - {from: [0, 8.25], to: [24, 8.25], doors: [3.0, 21.0]}   # corridor, north side
  - {from: [0, 5.75], to: [24, 5.75], doors: [3.0, 21.0]}   # corridor, south side
  - {from: [12, 8.25], to: [12, 14], doors: [3.0]}          # north-west | north-east, y = 11.25
  - {from: [12, 0], to: [12, 5.75], doors: [2.75]}          # south-west | south-east, y = 2.75
rooms:
  corridor: {rect: [0, 5.75, 24, 8.25]}
  north_west: {rect: [0, 8.25, 12, 14]}
  north_east: {rect: [12, 8.25, 24, 14]}
  south_east: {rect: [12, 0, 24, 5.75]}
  south_west: {rect: [0, 0, 12, 5.75]}
depot: {at: [12, 7]}
patrol_points:
  p1: {at: [7, 11], room: north_west}
  p2: {at: [16, 11.5], room: north_east}
  p3: {at: [21, 12], room: north_east}
  p4: {at: [16, 2.5], room: south_east}
  p5: {at: [7, 3], room: south_west}
  p6: {at: [3, 2], room: south_west}
sources:
  - {name: valve_north, at: [12, 12.4], strength_gy_per_h_at_1m: 300, radius_m: 0.5}
  - {name: valve_south, at: [12, 1.6], strength_gy_per_h_at_1m: 300, radius_m: 0.5}
mission:
  visits_per_point: 3
  max_risk: 0.2
  min_battery_pct: 20
  inspection_s: 4
  option_time_limit_s: 150
  mission_time_limit_s: 2400
# The plant's disturbances (docs/physics.md, "Noise"): each source's output varies from mission
# to mission (5 %), each inspection takes a little more or less time (10 %).
noise:
  source_strength_spread: 0.05
  inspection_time_spread: 0.1
