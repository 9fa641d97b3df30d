# A UAV agent over woodland: helicopters fly and hover, UAVs cross fast, ground units below.
name: air-threat
version: 2  # v2: RGB rendered at twice the size and averaged down (render.supersample)
description: UAV agent; two helicopters (flying, hovering), two fast UAVs, ground units below
frames: 100
seed: 2
camera: {tilt_deg: 12.0, mount_xyz_m: [0.3, 0.0, -0.2]}
# its targets are 10-20 px wide at 60-150 m: with 4x multisampling alone their edges, and so their
# stereo, lock toward whole pixels (README, session 21)
render: {lighting: noon, haze: 0.35, supersample: 2}
agent: {kind: uav, altitude_m: 28.0, speed_mps: 12.0, turns: [{t_s: 4.0, yaw_rate_dps: -110, duration_s: 1.2}]}
targets:
  - {unit: hel, behaviour: fly, speed_mps: 22, distance_m: [60, 90], appear_s: 2.0, altitude_m: 25}
  - {unit: hel, behaviour: hover, distance_m: [70, 100], appear_s: 6.0, altitude_m: 18}
  - {unit: uav, behaviour: fly, speed_mps: 30, distance_m: [40, 70], appear_s: 3.0, altitude_m: 30}
  - {unit: uav, behaviour: fly, speed_mps: 35, distance_m: [50, 80], appear_s: 7.0, altitude_m: 24}
  - {unit: ml, behaviour: parked, distance_m: [50, 80], appear_s: 5.0}
  - {unit: tank, behaviour: drive, speed_mps: 8, distance_m: [50, 80], appear_s: 8.0}
