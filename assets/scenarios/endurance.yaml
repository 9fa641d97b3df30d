# The long run of the SLAM memory and speed benchmark (eval.slam_bench): 2,000 frames (200 s) of a
# ground agent orbiting a group of parked and moving units on woodland hills.
name: endurance
version: 1
description: 2000 frames orbiting parked and moving units (SLAM memory / speed benchmark)
frames: 2000
seed: 5
agent: {kind: ground, path: orbit, speed_mps: 6.0, speed_variation: 0.2}
targets:
  - {unit: tank, behaviour: parked, distance_m: [30, 40]}
  - {unit: ml, behaviour: parked, distance_m: [30, 45]}
  - {unit: apc_camo, behaviour: drive, speed_mps: 5, distance_m: [30, 50]}
  - {unit: truck, behaviour: drive, speed_mps: 6, distance_m: [30, 50]}
  - {unit: hel, behaviour: hover, distance_m: [40, 60], altitude_m: 15}
