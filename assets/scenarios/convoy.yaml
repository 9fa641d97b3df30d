# A column of vehicles crossing the agent's view on a desert plain, a parked escort, a slow agent.
name: convoy
version: 1
description: desert, a column of five vehicles crossing the view, a parked escort, slow agent
frames: 120
seed: 1
world: {ground: desert, relief_m: 3.0, trees: 10, bushes: 60, rocks: 90}
render: {lighting: low_sun, haze: 0.2}
agent: {kind: ground, speed_mps: 3.0, speed_variation: 0.2, vibration_deg: 0.5}
targets:
  - {unit: truck, behaviour: drive, count: 2, speed_mps: 9, distance_m: [45, 60], appear_s: 3.0}
  - {unit: apc, behaviour: drive, speed_mps: 9, distance_m: [45, 60], appear_s: 5.0}
  - {unit: mrapv, behaviour: drive, speed_mps: 9, distance_m: [45, 60], appear_s: 6.5}
  - {unit: jeep, behaviour: drive, speed_mps: 9, distance_m: [45, 60], appear_s: 8.0}
  - {unit: tank, behaviour: parked, distance_m: [30, 40], appear_s: 6.0}
