"""The physics simulator: PyBullet plant, path-following control, multi-robot option execution.

- :mod:`~amarl_sim.sim.physics`: the plant in PyBullet (the only module here that imports it);
- :mod:`~amarl_sim.sim.controller`: pure pursuit and the wheel commands;
- :mod:`~amarl_sim.sim.state`: the mission's record of each robot and option;
- :mod:`~amarl_sim.sim.traffic`: the robot-robot traffic rules and their geometry;
- :mod:`~amarl_sim.sim.mission`: options executed for a fleet at once, routes driven to the end.
"""
