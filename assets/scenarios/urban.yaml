# Ruins, urban camouflage, occlusion; the agent weaves between walls with two fast turns.
name: urban
version: 1
description: ruined town, urban camouflage, heavy occlusion, two fast turns
frames: 100
seed: 3
world: {ground: urban, relief_m: 1.5, ruins: 60, trees: 15, bushes: 30, rocks: 40, clear_radius_m: 5.0}
render: {lighting: overcast, haze: 0.25}
agent:
  kind: ground
  speed_mps: 6.0
  turns:
    - {t_s: 2.5, yaw_rate_dps: 140, duration_s: 0.8}
    - {t_s: 6.5, yaw_rate_dps: -150, duration_s: 0.8}
targets:
  - {unit: tank_camo, behaviour: drive, speed_mps: 6, distance_m: [25, 45], appear_s: 2.0}
  - {unit: mrapv, behaviour: drive, speed_mps: 8, distance_m: [25, 45], appear_s: 5.0}
  - {unit: jeep, behaviour: parked, distance_m: [20, 35], appear_s: 1.5}
  - {unit: apc_camo, behaviour: parked, distance_m: [25, 40], appear_s: 4.0}
  - {unit: truck, behaviour: parked, distance_m: [30, 45], appear_s: 7.5}
sampling: {camouflage_occlusion: true}
