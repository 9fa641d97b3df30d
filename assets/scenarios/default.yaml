# The short scenario of the demo and the tests: a ground agent on woodland hills, a few moving and
# parked targets, and one fast turn (peak 130 deg/s).
name: default
version: 1
description: short woodland run, 3 moving and 3 parked targets, one fast turn
frames: 60
seed: 0
camera: {width: 640, height: 480, hfov_deg: 80, baseline_m: 0.4, hz: 10}
agent:
  kind: ground
  speed_mps: 7.0
  turns:
    - {t_s: 3.2, yaw_rate_dps: 130, duration_s: 1.0}
targets:
  - {unit: tank, behaviour: drive, speed_mps: 7, distance_m: [30, 50], appear_s: 1.5}
  - {unit: apc_camo, behaviour: drive, speed_mps: 9, distance_m: [30, 60], appear_s: 2.5}
  - {unit: truck, behaviour: drive, speed_mps: 11, distance_m: [35, 60], appear_s: 4.5}
  - {unit: tank_camo, behaviour: parked, distance_m: [25, 45], appear_s: 1.0}
  - {unit: ml, behaviour: parked, distance_m: [30, 55], appear_s: 2.0}
  - {unit: hel, behaviour: hover, distance_m: [40, 70], appear_s: 3.5, altitude_m: 12}
