# Training data for the segmentation model: the paper's four sampling strategies (multi-angle,
# camouflage + partial occlusion, lighting variation, manoeuvres) over random units of Table 1.
# Each strategy is a flag under `sampling`; `random_targets` draws units per seed.
name: train
version: 1
description: segmentation training data, all four sampling strategies, random units per seed
frames: 40
seed: 100
camera: {hz: 5.0}
world: {ground: random}
imu: {hz: 200.0}
agent: {kind: ground, speed_mps: 5.0, random_turns: 1}
random_targets: 8
sampling: {multi_angle: true, camouflage_occlusion: true, lighting_variation: true, maneuvers: true}
