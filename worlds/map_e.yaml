# Map E: a facility-scale plant for six robots (four Runners, two Scutums). Fourteen rooms on
# both sides of two east-west corridors off a north-south spine that holds the depot: robots
# bound for either corridor meet in the spine and at its two doors. Four internal doors join
# neighbouring rooms. Three leaks (500 Gy/h at 1 m) stand 1.6 m from p1 (room 1_4), p2 (room
# 1_2) and p3 (room 4_1): like Map B's two leaking rooms, points meant for a Scutum (shielding
# 0.1); three mild valves (80-150 Gy/h) stand 2 m from p18, p19 and p20. Laid out by
# amarl_sim.world_generator (seed 11, 14 rooms, 24 points, 6 sources, 3 of them strong, 2
# corridors, 4 internal doors), then named and described by hand. Bundled as E (its facts and
# figures: docs/worlds.md and docs/scale.md). Its limits (risk bound 0.75, battery minimum 10 %)
# were set from its planned paths' model table (benchmarks/allocation_cost.py). Each point is
# inspected twice per mission (V = 2): with the paper's three rounds, six batteries could not
# cover 24 points on the team-calibrated table at any minimum (at 10 %, proved infeasible);
# with two, on its own calibrated table (targeted, on the visibility paths), the least-energy
# allocation within the batteries breaks the risk bound (team risk 0.8065), and the synthesis
# verifies team risk 0.3515 (the Scutums on the three leaks, the shield required).
name: E
description: Fourteen rooms off two corridors and a spine, 24 patrol points, 3 leaking rooms
  only a Scutum should serve, 4 Runners and 2 Scutums
# One visibility roadmap per footprint plans every leg (docs/worlds.md, "The planner"): 3.5 s
# cold where OMPL's legs took 16 to 20 minutes, each path within about 1 % of the shortest at
# the robot's clearance (docs/scale.md).
planner: visibility
outline:
- [0, 0]
- [37.0, 0]
- [37.0, 44.0]
- [0, 44.0]
wall_thickness_m: 0.2
wall_height_m: 1.0
door_width_m: 1.4
walls:
- from: [3.0, 9.75]
  to: [37.0, 9.75]
  doors: [4.25, 12.75, 21.25, 29.75]
- from: [3.0, 12.25]
  to: [37.0, 12.25]
  doors: [4.25, 12.75, 21.25, 29.75]
- from: [3.0, 22.0]
  to: [37.0, 22.0]
- from: [3.0, 31.75]
  to: [37.0, 31.75]
  doors: [4.25, 12.75, 21.25]
- from: [3.0, 34.25]
  to: [37.0, 34.25]
  doors: [4.25, 12.75, 21.25]
- from: [3.0, 0]
  to: [3.0, 44.0]
  doors: [11.0, 33.0]
- from: [11.5, 0.0]
  to: [11.5, 9.75]
  doors: [4.875]
- from: [20.0, 0.0]
  to: [20.0, 9.75]
  doors: [4.875]
- from: [28.5, 0.0]
  to: [28.5, 9.75]
  doors: [4.875]
- from: [11.5, 12.25]
  to: [11.5, 22.0]
- from: [20.0, 12.25]
  to: [20.0, 22.0]
- from: [28.5, 12.25]
  to: [28.5, 22.0]
- from: [11.5, 22.0]
  to: [11.5, 31.75]
- from: [20.0, 22.0]
  to: [20.0, 31.75]
- from: [28.5, 22.0]
  to: [28.5, 31.75]
- from: [11.5, 34.25]
  to: [11.5, 44.0]
- from: [20.0, 34.25]
  to: [20.0, 44.0]
  doors: [4.875]
- from: [28.5, 34.25]
  to: [28.5, 44.0]
rooms:
  spine:
    rect: [0, 0, 3.0, 44.0]
  corridor_1:
    rect: [3.0, 9.75, 37.0, 12.25]
  corridor_2:
    rect: [3.0, 31.75, 37.0, 34.25]
  room_1_1:
    rect: [3.0, 0.0, 11.5, 9.75]
  room_2_1:
    rect: [3.0, 12.25, 11.5, 22.0]
  room_3_1:
    rect: [3.0, 22.0, 11.5, 31.75]
  room_4_1:
    rect: [3.0, 34.25, 11.5, 44.0]
  room_1_2:
    rect: [11.5, 0.0, 20.0, 9.75]
  room_2_2:
    rect: [11.5, 12.25, 20.0, 22.0]
  room_3_2:
    rect: [11.5, 22.0, 20.0, 31.75]
  room_4_2:
    rect: [11.5, 34.25, 20.0, 44.0]
  room_1_3:
    rect: [20.0, 0.0, 28.5, 9.75]
  room_2_3:
    rect: [20.0, 12.25, 28.5, 22.0]
  room_3_3:
    rect: [20.0, 22.0, 28.5, 31.75]
  room_4_3:
    rect: [20.0, 34.25, 28.5, 44.0]
  room_1_4:
    rect: [28.5, 0.0, 37.0, 9.75]
  room_2_4:
    rect: [28.5, 12.25, 37.0, 22.0]
depot:
  at: [1.5, 11.0]
  room: spine
patrol_points:
  p1:
    at: [30.75, 2.875]
    room: room_1_4
  p2:
    at: [13.75, 2.875]
    room: room_1_2
  p3:
    at: [5.25, 37.125]
    room: room_4_1
  p4:
    at: [13.75, 37.125]
    room: room_4_2
  p5:
    at: [30.75, 15.125]
    room: room_2_4
  p6:
    at: [5.25, 15.125]
    room: room_2_1
  p7:
    at: [22.25, 24.875]
    room: room_3_3
  p8:
    at: [13.75, 24.875]
    room: room_3_2
  p9:
    at: [22.25, 2.875]
    room: room_1_3
  p10:
    at: [5.25, 24.875]
    room: room_3_1
  p11:
    at: [13.75, 15.125]
    room: room_2_2
  p12:
    at: [22.25, 15.125]
    room: room_2_3
  p13:
    at: [5.25, 2.875]
    room: room_1_1
  p14:
    at: [22.25, 37.125]
    room: room_4_3
  p15:
    at: [34.75, 6.875]
    room: room_1_4
  p16:
    at: [17.75, 6.875]
    room: room_1_2
  p17:
    at: [9.25, 41.125]
    room: room_4_1
  p18:
    at: [17.75, 41.125]
    room: room_4_2
  p19:
    at: [34.75, 19.125]
    room: room_2_4
  p20:
    at: [9.25, 19.125]
    room: room_2_1
  p21:
    at: [26.25, 28.875]
    room: room_3_3
  p22:
    at: [17.75, 28.875]
    room: room_3_2
  p23:
    at: [26.25, 6.875]
    room: room_1_3
  p24:
    at: [9.25, 28.875]
    room: room_3_1
sources:
- name: leak_1
  at: [31.85, 1.775]
  strength_gy_per_h_at_1m: 500
  radius_m: 0.6
- name: leak_2
  at: [14.85, 1.775]
  strength_gy_per_h_at_1m: 500
  radius_m: 0.6
- name: leak_3
  at: [6.35, 38.225]
  strength_gy_per_h_at_1m: 500
  radius_m: 0.6
- name: valve_4
  at: [18.8, 42.8]
  strength_gy_per_h_at_1m: 150
  radius_m: 0.5
- name: valve_5
  at: [35.8, 20.8]
  strength_gy_per_h_at_1m: 80
  radius_m: 0.5
- name: valve_6
  at: [10.3, 20.8]
  strength_gy_per_h_at_1m: 100
  radius_m: 0.5
mission: {visits_per_point: 2, max_risk: 0.75, min_battery_pct: 10, inspection_s: 4, option_time_limit_s: 240,
  mission_time_limit_s: 7200}
noise: {source_strength_spread: 0.05, inspection_time_spread: 0.1}
