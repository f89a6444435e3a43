# Map B: the largest plant, for a heterogeneous team. Eight rooms off one corridor, the depot at
# the west end. The two east rooms hold a leaking reactor loop and a leaking pump: a Runner
# inspecting there takes more than the team's whole risk bound, a Scutum (shielding 0.1) a
# small part of it. A hot internal door joins the two north-west rooms.
name: B
description: Eight rooms, 8 patrol points, 2 hot rooms only a Scutum should serve
outline: [[0, 0], [34, 0], [34, 22], [0, 22]]
wall_thickness_m: 0.2
wall_height_m: 1.0
door_width_m: 1.4
walls:
  - {from: [0, 12.25], to: [34, 12.25], doors: [4.25, 12.75, 21.25, 27.5]}   # corridor, north
  - {from: [0, 9.75], to: [34, 9.75], doors: [4.25, 12.75, 21.25, 27.5]}     # corridor, south
  - {from: [8.5, 12.25], to: [8.5, 22], doors: [6.0]}     # north rooms 1 | 2, door at y = 18.25
  - {from: [17, 12.25], to: [17, 22]}
  - {from: [25.5, 12.25], to: [25.5, 22]}
  - {from: [8.5, 0], to: [8.5, 9.75]}
  - {from: [17, 0], to: [17, 9.75]}
  - {from: [25.5, 0], to: [25.5, 9.75]}
rooms:
  corridor: {rect: [0, 9.75, 34, 12.25]}
  north_1: {rect: [0, 12.25, 8.5, 22]}
  north_2: {rect: [8.5, 12.25, 17, 22]}
  north_3: {rect: [17, 12.25, 25.5, 22]}
  reactor_hall: {rect: [25.5, 12.25, 34, 22]}
  pump_room: {rect: [25.5, 0, 34, 9.75]}
  south_3: {rect: [17, 0, 25.5, 9.75]}
  south_2: {rect: [8.5, 0, 17, 9.75]}
  south_1: {rect: [0, 0, 8.5, 9.75]}
depot: {at: [3, 11]}
patrol_points:
  p1: {at: [4.5, 18], room: north_1}
  p2: {at: [12.5, 18], room: north_2}
  p3: {at: [21, 17.5], room: north_3}
  p4: {at: [30.5, 18.5], room: reactor_hall}
  p5: {at: [30.5, 3.5], room: pump_room}
  p6: {at: [21, 4.5], room: south_3}
  p7: {at: [12.5, 4.5], room: south_2}
  p8: {at: [4.5, 4.5], room: south_1}
sources:
  - {name: reactor_loop, at: [31.5, 19.5], strength_gy_per_h_at_1m: 500, radius_m: 0.6}
  - {name: pump_leak, at: [31.5, 2.5], strength_gy_per_h_at_1m: 500, radius_m: 0.6}
  - {name: valve_north, at: [8.5, 20.5], strength_gy_per_h_at_1m: 100, radius_m: 0.5}
mission:
  visits_per_point: 3
  max_risk: 0.25
  min_battery_pct: 25
  inspection_s: 4
  option_time_limit_s: 180
  mission_time_limit_s: 3600
# The plant's disturbances (docs/physics.md, "Noise"): each source's output varies from mission
# to mission (5 %), each inspection takes a little more or less time (10 %).
noise:
  source_strength_spread: 0.05
  inspection_time_spread: 0.1
