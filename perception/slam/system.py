"""`bfm slam`: dynamic-object-aware visual-inertial SLAM over a sequence, writing the run output.

Per frame k: ORB features on the left image with depth from the stereo pair (SGBM, never ground
truth); keypoints inside instance masks of moving targets are dynamic, the rest static; static
points of frame k-1 are carried to frame k by the dense flow (eq. 4) and snapped to ORB
keypoints; the camera pose comes from PnP + RANSAC, refined by Levenberg-Marquardt on SE(3)
with, in loose IMU mode, a soft prior from the GTSAM-preintegrated IMU prediction. A frame whose
visual tracking fails is reported lost and carried by the IMU (or a constant-velocity model).
Targets: the scene-flow moving test (eq. 7), persistent tracks (mask overlap under the flow,
then re-identification by the filters' predictions), class by vote, world position (depth from
the object stereo of perception/stereo/refine.py, the centre from the class's body fitted to the
mask, perception/slam/bodies.py) and velocity; a track is reported once confirmed by 5
measurements, none more than 0.5 s after the last, refuses measurements its filter cannot
explain, and the map's states are smoothed over a fixed lag.

Modes: ``full`` (masks, flow, IMU, targets) and ``static`` (the static-world baseline in the
spirit of ORB-SLAM2 stereo: descriptor matching only, no masks, no flow, no IMU, no targets).
The ablations switch single parts off (``use_flow``, ``use_masks``, ``imu="off"``).

Run output (DESIGN.md): trajectory.tum (T_world_cam0; origin at the first camera, world z up
along the first accelerometer sample, refined by the visual-inertial initialisation; without the
IMU the first camera's frame), targets.csv, map.ply, run.json.
``imu="tight"`` puts the IMU into the GTSAM window instead (CombinedImuFactor between consecutive
frames with velocity and bias states, perception/slam/backend.py); it turns the window on.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import defaultdict, deque
from dataclasses import asdict, dataclass, replace
from functools import partial
from pathlib import Path

import cv2
import numpy as np

from perception.priors import FilePriors, FramePriors, GTPriors, OraclePriors, PriorsSource
from perception.slam import frontend as fe
from perception.slam.backend import WindowFrame, WindowSmoother
from perception.slam.bodies import (
    CELL_VOXELS,
    DEFAULT_TEMPLATES,
    DEPTH_WEIGHT,
    SLEWING_CLASSES,
    HeadingSearch,
    fit_body,
    load_templates,
    slew_direction,
)
from perception.slam.imu import (
    ImuStream,
    combined_params,
    gravity_alignment,
    init_gravity_velocity,
    predict,
    preint_params,
)
from perception.slam.objects import (
    CHI2_3DOF_999,
    CVFilter,
    LagSmoother,
    StaticLandmarks,
    Tracker,
    boxes_overlap,
    centroid,
    flow_velocity,
    object_motion,
    position_sigma_m,
    scene_flow_moving,
    scene_flow_points,
)
from perception.slam.shapes import DEFAULT_OFFSETS, corrected_centre, load_offsets
from perception.stereo.refine import bbox, refine_mask_depth, refine_point_depth
from perception.stereo.sgm import SGMParams, SGMStereo
from sim import format as fmt
from sim.geometry import inv_T, make_T, so3_log

# a re-identification moves a lost track at most this far from its filter's prediction: after
# seconds of coasting the filter's covariance lets a same-class neighbour tens of metres away
# through the chi-square gate. Target RMSE with learned priors (the shipped 5200-step model), no
# cap / 10 / 5 m: urban 6.77 / 0.83 / 0.82 m (one track had jumped 70 m to another truck),
# convoy 2.28 / 1.57 / 1.15 m, default 1.48 / 1.48 / 0.99 m, air-threat 2.57 / 2.25 / 2.25 m; GT
# priors unchanged but for air-threat's IDF1 (0.77 -> 0.72 with 5 m; RMSE 2.86 -> 2.87 m)
REID_MAX_M = 5.0
# a merged mask (_split_merged): it covers this share of a lost track's flow-carried mask, and the
# stereo depth there lies within SPLIT_DEPTH_TOL_M (+5 %) of that track's predicted range, up to
# SPLIT_SURFACE_M nearer (its visible surface is nearer than its centre)
SPLIT_MIN_SHARE = 0.3
SPLIT_MIN_HITS = 2  # the lost track's measurements: a target seen twice before the merge may be confirmed by its parts
SPLIT_DEPTH_TOL_M = 1.0
SPLIT_SURFACE_M = 4.0
SPLIT_MIN_APART_M = 2.5  # the two tracks' predicted places: nearer, they are one target's two tracks
# the ground under a target (SlamConfig.airborne_height_m): this low percentile of the heights of
# the static map's points within this horizontal radius, where it has at least this many
AIRBORNE_GROUND_RADIUS_M = 15.0
AIRBORNE_GROUND_PERCENTILE = 10.0
AIRBORNE_GROUND_POINTS = 5
TRACK_SNAP_PX = 0.1  # see DynamicSLAM._track: a landmark's track goes on only this near its keypoint
FAR_FALLBACK_INLIERS = 3  # fewer near static points than this many times min_inliers: far ones join
# the fastest scene flow a young track's heading is taken from (SlamConfig.flow_heading_hits), m/s
FLOW_MAX_SPEED_M_S = {"ground": 30.0, "air": 80.0}
BODY_MAX_SHIFT_M = 3.0  # a body fit farther than this from the centroid estimate is not trusted
# a second heading search's turn smaller than this leaves the filter's place (SlamConfig.rebase_var):
# the old heading's fits were nearly the new one's (30 deg: the search's coarse spacing)
REBASE_MIN_TURN_DEG = 30.0
# the filter's noise of a body-fit centre across the viewing ray (m). Per frame the fit errs by
# ~0.2-0.3 m across the ray, but the errors are correlated over frames; target RMSE (GT priors)
# for 0.5 / 1.0 m / the isotropic centroid noise: default 0.74 / 0.79 / 0.90 m, convoy 0.56 / 0.56 /
# 0.54 m, urban 1.59 / 1.52 / 1.52 m, air-threat 3.84 / 3.65 / 3.77 m, velocity RMSE default 0.55 /
# 0.46 / 0.49 m/s, air-threat 3.17 / 2.97 / 3.46 m/s
BODY_SIGMA_M = 1.0


# a body fit's error along the ray depends on the mask's size more than on its distance: with
# true poses and the targets' refined stereo (four scenarios, every 3rd frame, throwaway script)
# it is 0.1-0.3 m RMS over 800 px and 2-6 m under 100 px; as a disparity error, about 1/sqrt(n)
# px (n: the mask's pixels) with a floor of 0.025 px. The along-ray noise of a fit is that, plus
# BODY_FLOOR_M, where it is below the distance-only model. Target RMSE, GT priors, over the 16
# sequences of the evaluation set (the scenarios' own seeds and 10-12), median per scenario,
# distance-only -> this: default 0.74 -> 0.70 m, urban 0.87 -> 0.83, convoy 0.58 -> 0.56,
# air-threat 2.78 -> 2.71 (better on 14 of the 16; a throwaway script's config overrides). The
# filter takes this disparity noise times SlamConfig.body_disparity_scale (0.5 since session 32),
# the gate as it is
BODY_DISPARITY_PX_SQRT_N = 1.0
BODY_DISPARITY_FLOOR_PX = 0.025
BODY_FLOOR_M = 0.2


def cut_by_border(mask: np.ndarray) -> bool:
    """Whether a mask touches the image border (the target may go on outside the image)."""
    box = bbox(mask)
    return box is not None and (box[0] == 0 or box[2] == 0 or box[1] == mask.shape[0] or box[3] == mask.shape[1])


def body_covariance(
    ray: np.ndarray,
    fx: float,
    baseline_m: float,
    dsig: float,
    n_px: int | None = None,
    exact_depth: bool = False,
    scale: float = 1.0,
) -> np.ndarray:
    """World covariance of a body-fit centre seen along ``ray`` (camera to centre, world): the
    centroid's noise along the ray (position_sigma_m: stereo depth), or less for a mask of
    ``n_px`` pixels (the constants above; an unrefined mask's disparity, ``dsig`` over 0.1 px,
    keeps at least ``dsig``), and BODY_SIGMA_M across it. ``exact_depth``: the mask's depth is
    the truth (an error-budget oracle, priors.OraclePriors), so the fit errs along the ray as
    across it, BODY_SIGMA_M; with the stereo's noise claimed instead, the oracle's filters had
    averaged its exact measurements as if they were stereo's, and the oracle overstated what
    perfect target depth leaves (air-threat, GT priors, target RMSE medians of the six
    sequences' halves 0.66 / 0.57 -> 0.37 / 0.51 m). ``scale``: the mask-size model's disparity
    noise times this (SlamConfig.body_disparity_scale)."""
    if exact_depth:
        return BODY_SIGMA_M**2 * np.eye(3)
    d = float(np.linalg.norm(ray))
    u = ray / max(d, 1e-9)
    along = position_sigma_m(d, fx, baseline_m, dsig)
    if n_px is not None and n_px > 0:
        ds = max(
            scale * max(BODY_DISPARITY_PX_SQRT_N / np.sqrt(n_px), BODY_DISPARITY_FLOOR_PX), dsig if dsig > 0.1 else 0.0
        )
        along = min(along, BODY_FLOOR_M + d * d * ds / (fx * max(baseline_m, 1e-6)))
    return BODY_SIGMA_M**2 * np.eye(3) + (along**2 - BODY_SIGMA_M**2) * np.outer(u, u)


@dataclass
class SlamConfig:
    mode: str = "full"  # full | static
    imu: str = "loose"  # loose | tight (IMU factors in the window; turns the window on) | off
    use_flow: bool = True
    use_masks: bool = True
    orb_features: int = 1500
    max_depth_m: float = 60.0  # stereo depth beyond this is too noisy for pose estimation
    far_depth_m: float = 200.0  # ... unless too few points are nearer: then up to this
    # static points between max_depth_m and this (m) join the pose's last refinement where they
    # agree with the near points' fit (0 or <= max_depth_m: none). Far points fix the rotation best
    # (their image motion hardly depends on their depth), but not the translation: in the RANSAC
    # itself they outvote the near points (learned priors, default seed 10, frame 31: 18 points of
    # an unmasked target 10 m away became inliers, the pose 9 cm off). At 60 m air-threat's pose
    # used only the ground's near band at the image's bottom, and its rotation drifted 0.06-0.29 deg
    # (`bfm eval`'s agent.rot_error_median_deg) in one direction; with these 0.02-0.13 deg (README,
    # session 22)
    rotation_depth_m: float = 150.0
    min_inliers: int = 15
    reproj_px: float = 2.0
    init_frames: int = 10
    moving_threshold_m: float = 0.15  # scene flow per frame interval (m)
    moving_share: float = 0.5
    # each moving target's SE(3) motion (eq. 5-6) as a velocity measurement of its filter: by
    # RANSAC + Kabsch per frame pair, or, with the window, from the window's e_mo / e_o terms.
    # Measured target velocity RMSE without the window: default 2.95 -> 2.14, convoy 4.33 -> 3.90,
    # but urban 4.29 -> 4.53 m/s (occlusions corrupt the flow correspondences), hence opt-in
    object_motion: bool = False
    object_points: int = 24  # dynamic points per target and frame in the window (e_mo terms)
    # targets' depth from one disparity plane fitted to each whole mask (perception/stereo/refine.py)
    # instead of SGM's per-pixel depth: median depth error inside GT masks on convoy 2.06 -> 0.41 m
    object_stereo: bool = True
    # the global map's target states are smoothed backwards over this many later frames (fixed-lag
    # RTS, perception/slam/objects.py LagSmoother); 0 = the causal filter's states, as online.
    # Session 20, once the smoother undid the prior each update used (`python -m eval.sweep --set
    # target_lag=N`), 15 -> 30 / 60: GT priors, the 24 sequences, target RMSE median / mean 0.445 /
    # 0.666 -> 0.451 / 0.650, 0.459 / 0.651 m (30: better on 17, worse on 6, convoy seed 11 0.455 ->
    # 0.479 the most); learned priors, the 16, 0.793 / 0.974 -> 0.787 / 0.970 m (session 12, before
    # that fix, 40 had been worse than 15). The map's rows are final this many frames later
    target_lag: int = 30
    # a target tested static is a landmark of the map: its states are held (up to this many) and
    # smoothed over the whole track when it ends or moves, so every row takes the estimate of all
    # its measurements, not just of the target_lag frames after it. The online estimate stays the
    # causal filter's. Session 18, target RMSE median / mean (`python -m eval.sweep --set
    # static_lag=N`), 0 -> 600: GT priors, the 24 sequences, 0.502 / 0.838 -> 0.485 / 0.823 m
    # (better on 15, worse on 7 by at most 0.04 m); learned priors (the shipped model), the 16
    # evaluation sequences, 0.794 / 1.045 -> 0.752 / 1.043 m (better on 8, worse on 5: air-threat
    # seed 12's launcher, 1.37 -> 1.90 m, its near views biased short); IDF1 unchanged. 0 = the
    # target_lag for all
    static_lag: int = 600
    # a parked target's heading, once the search has settled it (bodies.HeadingSearch, from its
    # first ~10 frames), is checked against its half turn as the viewpoint changes: each later
    # frame also fits the body turned round, and when over the last flip_views frames the turned
    # body's mean fit cost is lower by flip_margin and the heading's own mean is under
    # flip_max_cost (a body that explains its views; an occluded one's costs, 1.5-2.5, told front
    # from back wrongly), the heading turns round. Not for the tank, whose turret slews (its gun
    # tells front from back, bodies.slew_direction). 0 = no check. A throwaway script fitting all
    # 12 headings in every 2nd frame of the 24 sequences' parked targets (GT masks, stereo depth)
    # found the true heading's mean cost below its half turn's on 36 of the 41 that are not tanks.
    # Session 18, target RMSE median / mean (`python -m eval.sweep --set flip_views=N`), 0 -> 4:
    # GT priors, the 24 sequences, 0.485 / 0.823 -> 0.472 / 0.816 m (better on 8: urban seed 3
    # 1.135 -> 1.057, air-threat seed 2 1.752 -> 1.685; worse on 4 by at most 0.011 m; a margin of
    # 0.02 without the cost cap turned default seed 14's half-hidden helicopter round, 0.41 ->
    # 0.88 m, and swung launchers, nearly symmetric, back and forth; with the cap, a margin of 0.05
    # gave 0.499 / 0.785 m against this one's 0.472 / 0.783 with the tank votes below); learned priors, the 16
    # evaluation sequences, median 0.752 both, mean 1.043 both. The half turn is fitted from the
    # heading's own fit (from the track's start instead: the same but for 4 sequences, mean 0.783
    # against 0.782 m with the tank votes). With the true half turn given to
    # every settled heading (an oracle) the 24 would give 0.476 / 0.768 m. It costs a fit per such
    # target and frame (body fit 20 -> 32 ms a frame on the endurance run; frames/s unchanged, the
    # pipeline's other thread is the longer)
    flip_views: int = 4
    flip_margin: float = 0.1
    flip_max_cost: float = 1.0
    # the same check also fits the heading mirrored in the vertical plane across the view's ray
    # (2 psi + pi - yaw, psi the ray's azimuth): a far or small body seen nearly nose- or tail-on
    # casts nearly the same silhouette both ways, and its stereo cannot tell near end from far, but
    # the mirrored body's centre is metres along the ray from the true one. When its mean cost over
    # the last flip_views views is lower by reflect_margin (and lower than the half turn's, when
    # both are), the heading takes the latest view's mirror. Session 24, GT priors, the 24
    # sequences (`python -m eval.sweep --seqs runs/evalset/* runs/holdout/*`), target RMSE median /
    # mean 0.384 / 0.540 -> 0.384 / 0.535 m: air-threat seed 11 1.018 -> 0.898 m (its hovering
    # helicopter at 120 m 1.95 -> 1.60 m; its launcher, mirrored too, 0.12 -> 0.21 m), urban seed
    # 12 0.204 -> 0.200, urban seed 3 0.939 -> 0.961 m (a parked truck at 55 m 1.82 -> 1.89 m), the
    # rest unchanged (air-threat median 1.025 -> 0.965 m). With flip_margin's 0.1 instead: urban
    # seed 10's parked truck at 70 m was mirrored wrongly, 0.354 -> 0.601 m (the 24: 0.427 / 0.544
    # m). Only from reflect_min_range_m away: nearer, the stereo tells a body's near end from its
    # far one (the 24's mirrors all came at 55-120 m), and without the limit the mirror's fit cost
    # ~20 ms a frame on the endurance run (session 24, a busier machine); with it, `python -m
    # eval.slam_bench --limit 300`, three runs in turn (session 25): body fit 20.4 / 21.1 / 24.1
    # ms against 20.0 / 18.8 / 20.5 with the check off, 16.1 / 16.1 / 14.6 against 14.3 / 15.3 /
    # 14.5 frames/s
    flip_reflect: bool = True
    reflect_margin: float = 0.2
    reflect_min_range_m: float = 50.0
    # a parked tank (bodies.SLEWING_CLASSES) keeps voting its front with its gun's direction in
    # every view after the search settled its heading (bodies.slew_direction, as during the
    # search), and its heading turns round when the votes' sum points more than 120 deg from it
    # (cos < -tank_front_cos: the sim's turret swings up to 119 deg off the front). Session 18,
    # GT priors, the 24 sequences (`--set tank_front_votes=true`): convoy seed 14's tank, settled
    # the wrong way round, 1.611 -> 0.827 m (its gun pointed 130-150 deg off its first views'
    # front); default seed 12's, settled right, turned round (its gun's votes 140 deg off), 0.276 ->
    # 0.278 m, IDF1 0.947 -> 0.936; the rest unchanged: mean 0.816 -> 0.783 m. Learned priors, the
    # 16: default seed 12 1.026 -> 1.043 m, the rest unchanged; with the votes on the template the
    # fit used (as now), convoy seed 10 0.659 -> 0.397 m too (all 16: median 0.725, mean 1.026 m)
    tank_front_votes: bool = True
    tank_front_cos: float = 0.5
    # a parked target's settled heading is searched again (bodies.HeadingSearch, its candidates
    # starting at the heading, screened alongside the fit that keeps it) once its mask has this
    # many times the pixels of the largest the search screened; when the heading itself wins the
    # coarse round it stays, otherwise the new search's best replaces it. The search settles from
    # the first ~10 frames, often of a small far mask (air-threat seed 11's hovering helicopter:
    # 200 pixels at 140 m, settled 67 deg off, its along-ray error +2.6 m). research_growth_tank
    # for the tank, whose hull's heading its silhouette tells poorly (bodies.HeadingSearch). 0 =
    # never. Session 19, GT priors, the 24 sequences (`python -m eval.sweep --set ...`), target
    # RMSE median / mean 0.472 / 0.783 -> 0.471 / 0.721 m (better on 12: default seed 10's tank
    # 0.879 -> 0.547, urban seed 12's half-hidden truck 1.556 -> 0.733, urban seed 3 1.057 ->
    # 0.939, air-threat seed 11 1.726 -> 1.629; worse on 3: urban seed 10 0.244 -> 0.306; IDF1
    # median 0.931 -> 0.928). With 1.5 for the tank too: 0.495 / 0.726 m (default seed 10 0.465,
    # convoy seed 10 0.941 -> 0.758, but convoy seeds 12 / 13 0.422 / 0.405 -> 0.503 / 0.669); with
    # the tank left out: 0.471 / 0.735 m. Without the coarse-round rule (the new best always
    # taken; tank at 1.5): 0.495 / 0.726 m as with it, single sequences within 0.017 m. Growth
    # 1.25 / 2.0: 0.471 / 0.731, 0.471 / 0.756 m (urban seed 12 0.903 / 1.397 m); the second
    # search's rounds (HeadingSearch rounds) 1 / 4 instead of 2: 0.482 / 0.734, 0.472 / 0.764 m
    research_growth: float = 1.5
    research_growth_tank: float = 2.5
    # when the second search turns a parked target's heading by more than REBASE_MIN_TURN_DEG and
    # the new heading's fit explains that view better than the old one's, the centres its filter
    # took were fitted with the wrong body: its position's variance grows by this much (m^2;
    # CVFilter.forget), so that the new heading's fits place it (and pass the gate), and its held
    # rows all take the new place at the track's end. 0 = never. Session 20, GT priors, the 24
    # sequences, target RMSE median / mean 0.496 / 0.692 -> 0.445 / 0.666 m (urban seed 12's truck
    # 0.705 -> 0.198, default seed 10's tank 0.502 -> 0.329, seed 11 0.404 -> 0.340; worse: default
    # seed 0 0.284 -> 0.295, default seed 14 0.297 -> 0.322). Without the cost check: 0.500 / 0.715
    # m (default seed 14's helicopter, turned half round the wrong way, 0.297 -> 1.148); also when
    # turned round by the views (flip_views): 0.499 / 0.682 m (air-threat seed 2 1.584 -> 1.363,
    # default seed 10 0.499, urban seed 11 0.507 -> 0.793); on every heading change, the tank's
    # gun votes too, without the check: 0.783 / 0.804 m; 1 instead of 25: 0.445 / 0.668 m (urban
    # seed 12 0.278)
    rebase_var: float = 25.0
    # the targets' constant-velocity filters (objects.CVFilter): the white acceleration's sigma
    # (m/s^2) and the sigma of a new track's velocity (m/s, started at zero). Session 12, target
    # RMSE median / mean over the 16 evaluation and the 8 held-out sequences (GT priors, gyro bias
    # on; `python -m eval.sweep --set target_accel_sigma=A target_speed_sigma=S`): 2 and 5 (these)
    # 0.67 / 0.98 and 0.56 / 1.02 m; 4 and 5: 0.68 / 0.94, 0.58 / 1.00; 2 and 15: 0.74 / 0.96,
    # 0.77 / 1.03; 4 and 15: 0.75 / 0.95, 0.76 / 1.03; 3 and 10: 0.81 / 0.97, 0.73 / 1.02. No
    # setting wins on both; without the gyro bias 1 and 5 was worse everywhere (0.78 / 1.04, 0.88 /
    # 1.14), and the smoother's lag 40 instead of 15 too (0.80 / 1.03, 0.85 / 1.15)
    target_accel_sigma: float = 2.0
    target_speed_sigma: float = 5.0
    # the same for a flying helicopter or UAV (sim.format.AIRCRAFT_CLASSES; a parked one takes the
    # ground's): the simulator's aircraft weave at 5-17 m/s^2 and fly at 20-36 m/s, where ground
    # vehicles reach about 1.5 m/s^2 at most (ground-truth velocities, air-threat seeds 10-11,
    # convoy seed 14, default seed 10). Session 17, target RMSE mean over the six air-threat
    # sequences (GT priors, the border rule below on), accel / speed sigma 2 / 5 (the ground's):
    # 1.81 m; 5 / 5: 1.61; 10 / 5: 1.54; 15 / 5: 1.50; 10 / 30: 1.49; 10 / 15 (these): 1.47;
    # 15 / 15: 1.49; 20 / 15: 1.46 m (better than 2 / 5 on all six each time)
    target_accel_sigma_air: float = 10.0
    target_speed_sigma_air: float = 15.0
    # a new mask that no track's warped mask overlaps may still be a target seen before (after an
    # occlusion longer than the mask gap): it takes the track of the same class whose filter
    # predicts it within the chi-square gate, if that track was last seen at most this many frames ago
    reid_frames: int = 30
    # part a mask that also holds a lost track's pixels at that track's depth between the two
    # (_split_merged): a segmenter's mask of a target passing behind another can take both in.
    # Session 29, learned priors: urban seed 11 (a tank's mask took in a parked jeep's pixels over
    # 15 frames, and the tank's track was scored against the jeep) 2.562 -> 0.610 m, the other 15
    # of the 16 and all 24 with GT priors unchanged (no GT mask is parted)
    split_merged: bool = True
    # a track enters the output and the online estimate once its filter has taken this many
    # position measurements: short tracks of spurious or fragmentary detections stay out. Target
    # RMSE with learned priors, 0 / 3 / 5 hits: urban 4.57 / 4.57 / 3.51 m, convoy 2.68 / 2.53 /
    # 1.80 m (default 1.54 / 1.54 / 1.52, air-threat 3.91 / 3.92 / 3.98); GT priors convoy 0.88 ->
    # 0.86 m with 5. An innovation gate on the measurements was tried and made learned priors worse
    min_hits: int = 5
    # a moving target's heading (its body fit's yaw) while its track has taken fewer position
    # measurements than this: the median of its scene flow over the last frame (objects.flow_velocity)
    # instead of its filter's velocity, which the filter has not found yet (until then the heading
    # was screened as for a parked target, and a young moving target's fits erred along the ray by
    # 0.5-0.8 m median against 0.14 m later). A scene flow faster than FLOW_MAX_SPEED_M_S (its flow
    # carried the pixels onto the background) gives none. 0 = off. Session 23, GT priors, the 24
    # sequences, target RMSE median / mean 0.402 / 0.566 -> 0.384 / 0.540 m (21 of 24 better or
    # equal; without the speed cap 0.397 / 0.534 m, but convoy seed 14's truck, given 100-180 m/s
    # headings, lost its track: IDF1 0.883 -> 0.783)
    flow_heading_hits: int = 5
    # a confirmed track refuses a position measurement whose innovation exceeds this chi-square
    # value (3 dof; 0 = no gate): a mask that merged two targets or took in another one. Target RMSE
    # with learned priors, no gate / 16.3 / 30: convoy 3.47 / 2.52 / 2.71 m, urban 3.88 / 3.51 /
    # 3.47 m, default 1.33 / 1.67 / 1.33 m, air-threat 3.83 / 3.36 / 3.83 m; GT priors unchanged by 30.
    # Session 17, with the sigmas above and below better matched to the errors, 30 -> 16.3 (the
    # 99.9 % quantile; `--set target_gate=G`): GT priors, the 24 sequences, target RMSE median 0.502
    # both, mean 0.866 -> 0.838 m (5 better, 2 worse by under 0.02 m; 60: mean 0.899 m); learned
    # priors, session 16's 16 sequences, median 0.843 -> 0.794 m, mean 1.100 -> 1.045 m (6 better,
    # 3 worse by under 0.03 m); IDF1 median, GT priors 0.931 both, learned 0.817 -> 0.814
    target_gate: float = 16.3
    # a track not yet confirmed (fewer than min_hits measurements) whose filter cannot explain a
    # measurement (target_gate) starts again from it, its earlier rows dropped: its first masks were
    # of another target, or of two merged (a track that began 15 m short on a mask of a parked
    # launcher and a transport behind it, and carried the wrong velocity for 20 frames). Session
    # 29: GT priors, the 24, target RMSE median / mean 0.384 / 0.535 -> 0.361 / 0.515 m (urban seed
    # 3 0.961 -> 0.744, seed 14 0.471 -> 0.186; none worse by more than 0.008 m; IDF1 median 0.926
    # -> 0.920, the dropped rows now misses); learned priors, the 16, 0.700 / 0.772 -> 0.649 /
    # 0.742 m (default seed 12 0.979 -> 0.526)
    young_restart: bool = True
    # a track not yet confirmed that takes a measurement more than this long (s) after its last
    # starts again from it, its earlier rows dropped: min_hits measurements spread thin over the
    # sequence (a fragment of a mask now and then, re-identified by its filter's prediction) do not
    # confirm a track. 0 = off. Session 33, learned priors, convoy seed 13: a track of five
    # fragments near the convoy's trucks, labelled tank (frames 16, 17, 30, 32, 40), was matched to
    # a truck 12.1 m off, 736 of the run's 838 m^2. Over the four phases (`python -m eval.draws ...
    # --priors learned-s18 --set young_max_gap_s=0` for the old), target RMSE median / mean 0.587 /
    # 0.767 -> 0.587 / 0.731 m (convoy seed 13 1.99 / 2.17 / 2.16 -> 0.70 / 1.10 / 1.08 m at 0 /
    # 15 / 22.5 deg; no other sequence moved by more than 0.02 m; IDF1 0.804 -> 0.803); GT priors
    # unchanged (0.434 / 0.581 m, every sequence's RMSE the same)
    young_max_gap_s: float = 0.5
    # a track whose centre stands more than this (m) above the ground the static map shows round
    # it (AIRBORNE_GROUND_*) flies: where its masks call it a ground vehicle, it takes the aircraft
    # class among its votes, or the one whose body's height best matches its mask's (until it comes
    # down to half this height). The world's up is the IMU's: without the IMU, off. 0 = off.
    # Session 34: the learned segmenter called air-threat's helicopters tanks or jeeps (8 tracks of
    # phase 0, 530 of its 2,262 m^2), and a tank's body placed them 4 m off across the ray. On the
    # final maps of phase 0 the matched ground targets stood -1.2 to 4.5 m above the ground so
    # measured and the aircraft 11 to 32 m (but two short tracks matched to helicopters, 2 m).
    # Over the four phases (`python -m eval.draws ... --priors learned-s18 [--set
    # airborne_height_m=0]`), learned priors 0.587 / 0.731 -> 0.568 / 0.706 m (air-threat seed 13
    # 2.36 -> 2.03, seed 14 0.79 -> 0.62 m median; seed 11 1.21 -> 1.20, worse at 0 and 7.5 deg,
    # 1.12 -> 1.20 m); GT priors the same bytes (their classes are right)
    airborne_height_m: float = 8.0
    # a track's class is its masks' classes voted by their pixels, not one vote a mask: a near
    # view's large mask is classified more surely than a far one's few pixels. Session 35, learned
    # priors, phase 0 (`python -m eval.sweep ... --priors learned-s18 --set vote_by_pixels=false`):
    # 0.559 / 0.672 -> 0.556 / 0.663 m (better on 8 of the 24, worse on 2: convoy seed 10 0.567 ->
    # 0.576, air-threat seed 14 0.631 -> 0.645 m; the square root of the pixels: 0.556 / 0.665 m);
    # over the four phases (`python -m eval.draws ... --priors learned-s18`) 0.568 / 0.706 -> 0.568
    # / 0.700 m, every draw's mean lower. GT priors: the same bytes (a track's masks are one class)
    vote_by_pixels: bool = True
    # a mask of fewer pixels gives its track no position measurement (its class vote still
    # counts): at 640x480 that is under ~6x6 px, a target 150 m away, where the mask's disparity
    # (1-1.5 px) cannot be fitted and SGM's errs by tens of metres; the learned detector, which runs
    # at 320x240, does not find such targets at all. Target RMSE / IDF1, GT priors, 60 frames, for
    # 0 / 30 / 60 / 120 px: air-threat 3.45 / 2.87 / 2.81 / 2.73 m, 0.75 / 0.76 / 0.69 / 0.68; urban
    # 1.51 / 1.41 / 1.16 / 0.78 m, 0.91 / 0.92 / 0.89 / 0.85; convoy 0.40 / 0.37 / 0.34 / 0.30 m,
    # 0.95 / 0.95 / 0.95 / 0.92; default 0.32 m throughout. Larger floors buy RMSE with coverage
    min_target_px: int = 30
    # a detection of a lower score (the priors' own, as written) makes no target: its pixels stay in
    # the instance image and are left out of the camera's points too (neither background nor a
    # target). 0 takes every detection the priors hold. Session 15's learned priors (kept down to a
    # class score of 0.35), the four scenarios' own seeds (`python -m eval.sweep --priors
    # learned-s15 --set min_detection_score=S`), 0 / 0.3 / 0.4: target RMSE default 0.454 / 0.437 /
    # 0.417 m, urban 3.67 / 0.73 / 0.89, convoy 0.399 / 0.400 / 0.401, air-threat 2.22 / 2.22 /
    # 2.26; IDF1 0.86 / 0.91 / 0.92, 0.67 / 0.76 / 0.78, 0.91 / 0.90 / 0.90, 0.69 / 0.68 / 0.68;
    # ATE within 3 mm. Ground-truth priors score 1
    min_detection_score: float = 0.3
    # a target farther from the camera than this (its filtered position) is tracked but not
    # reported (targets.csv, the online estimate): at 150 m its disparity is 1 px and its depth
    # errs by 10-20 m. Target RMSE (m) / MOTA, GT priors, 60 frames of air-threat, seeds 10, 11, 12
    # and the preset's, unlimited -> 150 m: 1.49 / 0.91 -> 1.49 / 0.91, 2.72 / 0.84 -> 2.03 /
    # 0.82, 2.85 / 0.68 -> 1.50 / 0.68, 2.78 / 0.59 -> 2.24 / 0.63; the 12 ground sequences of
    # those seeds unchanged (a throwaway script running `bfm slam` and `bfm eval` on each; cutting
    # the rows of the unlimited runs at 120 m instead gave 1.47-1.89 m with MOTA 0.56-0.89). 0
    # reports every distance
    max_target_range_m: float = 150.0
    # per-class offsets of the visible centre from the target's centre, learned on the training
    # split (perception/slam/shapes.py); "" = none
    class_offsets: str = str(DEFAULT_OFFSETS)
    # each target's centre from its class's whole body fitted to the mask and its depth
    # (perception/slam/bodies.py: learned occupancy templates, render-and-compare), started from
    # the offset-corrected centroid; "" = the centroid alone
    body_templates: str = str(DEFAULT_TEMPLATES)
    body_yaws: int = 12  # headings screened while a target's heading is unknown
    # where that circle of headings starts (deg; the first is this, the next 360 / body_yaws on).
    # The grid's phase is arbitrary, but a parked target's discrete choice can fall either way
    # with it: `python -m eval.draws --draw heading_phase_deg=0,7.5,15,22.5` judges a change over
    # several phases (README, session 31)
    heading_phase_deg: float = 0.0
    body_depth_weight: float = DEPTH_WEIGHT  # the depth term's weight in a body fit's cost (bodies.DEPTH_WEIGHT)
    # a refined mask's depth is one disparity plane (object_stereo): with this, a body fit's cost
    # compares it with the plane of the body's own surface over the same cells, not with the
    # surface (bodies._inverse_depth_plane); where the fit goes does not change. Against a plane a
    # body turned face-on fits better than the true one seen corner-on, and the heading search
    # leans to the flat view (tests/unit/test_bodies.py). Session 32, over the four phases
    # (`python -m eval.draws ... --set body_plane_depth=true body_disparity_scale=1`, before the
    # scale was 0.5), GT priors, target RMSE median / mean 0.506 / 0.602 m without, 0.509 / 0.611
    # with, 0.522 / 0.603 with body_depth_weight 1 too: convoy's parked tanks right more often,
    # default's wrong more often (README), so off
    body_plane_depth: bool = False
    # from this far away (m, the fit's start from the camera; 0 = never) a target's headings are
    # judged by their outline alone (bodies.shape_cost: the body tried along the ray for the best
    # fit of its outline): the heading search's screenings, and the half-turn, mirror and rebase
    # checks. Far off, the stereo errs by metres along the ray, and each heading's body sits where
    # its depth says; too near or too far for the mask, the true one's outline fits worse than a
    # wrong one's. Only for a parked aircraft (a hovering helicopter, whose outline no ground or
    # cover cuts). Session 33: air-threat's six hovering helicopters on true poses (GT masks, stereo,
    # 36 headings, every 4th frame; a throwaway script), the best heading of the costs pooled over
    # the frames lay within 10 deg of the truth on seeds 10, 11, 12, 14 by outline, on 10, 12, 14
    # by the fit's cost (seed 11: 52 deg off); both were half a turn off on seed 2 and mirrored on
    # seed 13. Over the four phases (`python -m eval.draws ... --set heading_shape_range_m=0` for
    # the old), target RMSE median / mean: GT priors 0.436 / 0.600 -> 0.434 / 0.581 m (every draw's
    # mean lower; default seed 14 at 22.5 deg 1.80 -> 0.88, default seed 0 0.31-0.40 -> 0.19-0.32,
    # air-threat seed 11 at 15 deg 1.10 -> 0.81 m; default seed 10 at 0 deg 0.31 -> 0.36 m), learned
    # priors 0.587 / 0.769 -> 0.587 / 0.767 m. For every class but the tank (ground targets too):
    # 0.495 / 0.608 m (urban's and default's parked trucks and launchers worse). 0 = off
    heading_shape_range_m: float = 50.0
    # the along-ray noise a body-fit centre claims in its track's filter: the mask-size model's
    # disparity noise (BODY_DISPARITY_PX_SQRT_N / sqrt(pixels), BODY_DISPARITY_FLOOR_PX) times this.
    # The gate (target_gate) keeps the noise at 1. Session 32, GT priors, the fits' errors along
    # the ray were 0.4-0.6 of what they claimed for moving targets (0.37 against 1.02 m RMS at 0-60
    # m, 1.15 against 3.37 at 60-100 m; a throwaway script over 9 sequences, frames 15 on); over the
    # four phases (`python -m eval.draws ... --set body_disparity_scale=1`), target RMSE median /
    # mean 0.506 / 0.602 m with 1, 0.436 / 0.600 with 0.5 (every draw's median under 0.46 m; moving
    # targets' along-ray RMSE 0.33 -> 0.31 m later in a track, 0.81 -> 0.77 m in its first 10
    # rows); learned priors 0.588 / 0.819 -> 0.587 / 0.769 m. Scale 0.35: 0.493 / 0.627 m, 0.7:
    # 0.446 / 0.592 m. With the gate on the tightened noise too (a throwaway patch): 0.437 / 0.604
    # m, and 222 measurements gated against 109 (README)
    body_disparity_scale: float = 0.5
    # a parked target's place in the map (targets.csv) from all the body fits of its settled
    # heading at once, each with this noise across its viewing ray (m) and its own along it
    # (objects.StaticLandmarks): as the agent passes, the rays turn and triangulate the place,
    # where each fit errs by metres along its ray (the stereo 70 m away, a heading's body placed
    # too deep or too shallow) and by ~0.2-0.3 m across it (GT priors, phase 0, parked targets'
    # rows: 0.21-0.26 m RMS across at every range, a throwaway script over the runs' targets.csv).
    # The filter keeps BODY_SIGMA_M across (1 m; its gate, its heading checks and the online
    # estimate are as before): with 0.3 m in the filter itself (a throwaway field) the gate refused
    # a parked truck's fits after its heading changed (urban seed 11, IDF1 0.890 -> 0.851).
    # Session 37, GT priors, phase 0 (`python -m eval.sweep --seqs runs/evalset/* runs/holdout/*
    # --set landmark_across_sigma_m=S`), target RMSE median / mean 0.392 / 0.561 m without, S =
    # 0.15 / 0.2 / 0.3 / 0.5: 0.378 / 0.536, 0.380 / 0.529, 0.381 / 0.525, 0.382 / 0.523 m
    # (air-threat seed 11's hovering helicopter at 85-141 m, its rays turning 15 deg: the run
    # 0.895 -> 0.502 m; seed 13 1.428 -> 1.001; no sequence worse by more than 0.02 m). Over the
    # four phases (`python -m eval.draws ... --draw heading_phase_deg=0,7.5,15,22.5 [--priors
    # learned-s18] [--set landmark_across_sigma_m=0]`): GT priors 0.434 / 0.582 -> 0.439 / 0.549 m
    # (every draw's mean lower), learned priors 0.568 / 0.700 (session 35) -> 0.537 / 0.691 m. Without
    # the settled-heading rule (every fit of a stretch summed, a throwaway version): 0.381 / 0.576
    # m, convoy seed 14's parked tank 0.32 -> 1.81 m (44 fits of a heading turned round later, 2.5
    # m short). 0 = the smoother's place; target_lag 0 (the map is the causal filter's) turns it off too
    landmark_across_sigma_m: float = 0.3
    # a mask cut by the image border whose body fit fails: its centroid still measures the target
    # (True), or the track takes nothing from it and keeps its vote (False). A target entering the
    # view shows a sliver whose centroid is metres off (convoy seed 14: a truck's first 48 px at
    # 81 m, 17 m short), and a filter started there holds a wrong velocity, so the wrong heading,
    # for 20 frames. Session 17, GT priors, the 24 sequences (`python -m eval.sweep --seqs
    # runs/evalset/* runs/holdout/* --set cut_centroids=true`, then false): target RMSE median
    # 0.556 -> 0.542 m, mean 1.027 -> 0.965 m, better on 13, worse on 3 (by at most 0.07 m);
    # IDF1 median 0.931 -> 0.926 (the frames it skips are misses). Reporting the filter's
    # prediction on those frames instead kept IDF1 (0.927) but gave back half the gain (mean 0.991)
    cut_centroids: bool = False
    # the disparity noise (px) of a target whose disparity plane was refused (it keeps SGM's depth:
    # a tiny, hidden or weakly textured mask; a refined one takes 0.08 px). SGM's median over such a
    # mask can err by px: urban seed 12's truck, 60-70 px behind walls, came out 13-27 m short of
    # 65 m. Session 17, GT priors, the 24 sequences (`--set unrefined_disparity_sigma_px=S`),
    # target RMSE median / mean: 0.25 px (SGM's sigma, before) 0.542 / 0.881 m; 0.5 (this) 0.502 /
    # 0.866 m, better on 17, worse on 7 (air-threat's by up to 0.05 m), IDF1 median 0.928 -> 0.931;
    # 1.0 0.512 / 0.862 m. Such masks left out instead (a vote only): 0.682 / 0.843 m (default's
    # parked targets lost measurements they needed: seed 12 0.40 -> 0.70 m)
    unrefined_disparity_sigma_px: float = 0.5
    # the IMU's prior on each frame-to-frame motion (loose mode). The rotation sigma is about what
    # the gyro's noise and an uncorrected 2e-3 rad/s bias leave over a 0.1 s interval (0.012 deg);
    # 0.3 deg left the far-range UAV's rotation to its vision. ATE, GT priors, 60 frames, sigma
    # 0.3 / 0.02 / 0.015 / 0.01 deg: air-threat 0.665 / 0.145 / 0.141 / 0.138 m, convoy 0.010 /
    # 0.006 / 0.005 / 0.004, urban 0.033 / 0.028 / 0.026 / 0.024, default 0.023 / 0.025 / 0.027 /
    # 0.027 (its target RMSE 0.32 / 0.33 / 0.33 / 0.43 m). The translation sigma hardly matters
    # (0.03 to 1 m, measured before the IMU gate: air-threat 0.185 to 0.146 m, the others within 1 mm)
    # Session 11, with the sharper front end (python -m eval.sweep --set imu_prior_sigma_deg=...,
    # GT priors): 0.015 / 0.03 / 0.05 / 0.1 deg gave a median ATE over
    # the 16 evaluation sequences (runs/evalset: the four scenarios, their own seeds and 10-12) of
    # 8.2 / 5.5 / 5.2 / 5.0 mm (convoy seed 12: 8.6 / 4.7 / 3.7 / 3.3 mm; air-threat's median
    # 69.6 / 72.4 / 75.3 / 80.6 mm); on 8 held-out sequences (seeds 13, 14) 0.015 / 0.03 / 0.05 gave
    # 7.9 / 7.1 / 7.3 mm, better on 3, worse on 4: the gain did not hold, so the physical sigma stays.
    # Weighing the pixel errors at their robust scale against it (vision then outweighs it ~100x)
    # gave ground medians like 0.1 deg and air-threat 54-133 mm
    imu_prior_sigma_m: float = 0.05
    imu_prior_sigma_deg: float = 0.015
    # loose mode: the gyro's bias estimated from the visual rotations (a Kalman filter, _observe_
    # gyro_bias); off, the prior carries the whole bias, up to ~0.02 deg a frame against its sigma.
    # Session 11: median ATE over the 16 evaluation sequences 8.2 -> 4.8 mm (air-threat's median
    # 69.6 -> 50.5 mm), but over the 8 held-out ones (seeds 13, 14) 7.9 -> 9.2 mm, 4 better and 4
    # worse, so it was opt-in. Session 12, all 24 together (GT priors, 60 frames, `python -m
    # eval.sweep --set gyro_bias=true|false`): ATE better on 18, worse on 6, median 7.9 -> 7.0 mm,
    # mean 22.5 -> 19.4 mm; target RMSE median 0.78 -> 0.56 m (convoy's 0.70 -> 0.46 m: a target
    # 50 m away moves 0.26 m per 0.3 deg of heading); the camera's rotation drift over the 60
    # frames falls from 0.3-1.1 deg to under 0.1 deg on the six convoy sequences (throwaway
    # script). Hence on by default (`bfm slam --no-gyro-bias`: the prior carries the bias)
    gyro_bias: bool = True
    # the visual rotation's sigma in the bias filter is the pose's Gauss-Newton one at the pixel
    # errors' robust scale times this. Measured (session 19, `python -m eval.bias_calibration SEQ...`:
    # each frame's visual rotation against the truth, divided by that sigma, GT priors): the errors are 2.4-4.5
    # times the sigma (RMS per axis; median |z| 1.7-3.0) on air-threat seeds 2 and 14, convoy,
    # default and urban seed 10, so with 1 the filter trusted each frame ~10x too much and its
    # chi-square gate refused most frames once it had converged. The 24 sequences (GT priors,
    # `--set gyro_bias_rot_scale=S`), S = 1 / 2 / 3 / 5: target RMSE median / mean 0.471 / 0.721,
    # 0.473 / 0.701, 0.474 / 0.696, 0.477 / 0.686 m (air-threat mean 1.389 / 1.358 / 1.301 / 1.288
    # m; seed 14 1.406 -> 0.944 m with 3, 0.99 with the true bias given); ATE median 3.9 mm for
    # all, air-threat's median 33.0 / 42.0 / 43.7 / 48.4 mm (the ground's mean 3.57 / 3.60 / 3.60
    # / 3.60 mm)
    gyro_bias_rot_scale: float = 3.0
    # once the IMU is initialised its prediction of the frame's motion guards the visual fit:
    # matches it misses by more than imu_gate_px are left out of PnP (moving points the masks
    # missed), and a visual motion more than imu_max_jump_m from it is refused (0 = off). The
    # prediction's miss of the final pose, GT / learned priors, 60 frames (logged by a throwaway
    # script): at most 0.024 m on the ground scenarios, 0.087 m on air-threat; convoy with learned
    # priors had one frame 0.52 m off (a missed truck's points won), which took its ATE from 0.011
    # to 0.146 m. ATE with learned priors, no gate / 10 / 5 / 3 px: convoy 0.146 / 0.726 / 0.011 /
    # 0.012 m (the 10 px gate locked onto the truck after the bad frame; with the jump test too:
    # 0.015 m), default 0.036 / 0.040 / 0.030 / 0.030, urban 0.011 / 0.011 / 0.009 / 0.011,
    # air-threat 0.122 / 0.118 / 0.119 / 0.116; GT priors, no gate -> 5 px: convoy 0.007 -> 0.006,
    # air-threat 0.152 -> 0.145 (both with the earlier 0.02 deg rotation sigma)
    imu_gate_px: float = 5.0
    imu_max_jump_m: float = 0.25
    # once initialised, the velocity takes this share of each frame's miss of the IMU's predicted
    # position (divided by the interval); 1 made it follow every visual error, and a 0.05 m error
    # is 0.5 m/s at 10 Hz. ATE, GT priors, "the evaluation set": 4 seeds of each benchmark scenario
    # (its own and 10-12, as `bfm bench --seeds 10 11 12 --frames 60` makes them), 60 frames, with
    # config overrides by a throwaway script; with the 4 px mask margin, median over seeds, gain 1 / 0.2 /
    # 0.1 / 0.05: air-threat 0.184 / 0.150 / 0.157 / 0.149 m (worst seed 0.311 / 0.235 / 0.179 /
    # 0.214), the ground scenarios within 1 mm; without the margin, 1 -> 0.2: air-threat 3.37 -> 0.92 m
    imu_velocity_gain: float = 0.2
    # keypoints within this many pixels of an instance mask are neither background nor target: a
    # corner on a target's silhouette lies just outside its mask and moves with the target. ATE,
    # GT priors, the evaluation set, median (worst) over seeds, margin 0 / 2 / 4 / 6 px (gain 0.2):
    # air-threat 0.915 (2.148) / 0.335 (0.578) / 0.150 (0.235) / 0.149 (0.190) m, convoy 0.016
    # (0.024) / 0.009 (0.016) / 0.009 (0.011) / 0.009 (0.016), default 0.027 / 0.030 / 0.030 /
    # 0.032, urban 0.025 / 0.026 / 0.026 / 0.025
    mask_margin_px: int = 4
    # SGM's disparities corrected by the sub-pixel table learned on training data
    # (perception/stereo/subpixel.py; off: SGM's own). ATE, the evaluation set, median (worst), off
    # -> on: default 0.030 (0.039) -> 0.010 (0.013) m, urban 0.026 (0.029) -> 0.012 (0.029),
    # convoy 0.009 (0.011) -> 0.010 (0.023), air-threat 0.150 (0.235) unchanged (no keypoints
    # that near)
    stereo_subpixel: bool = True
    # SGM's disparity range (px, a multiple of 16; the nearest depth it sees is fx b / range: 1.6 m
    # at 96, 2.4 m at 64). SGM gives no depth in the image's leftmost `range` columns. Session 30,
    # 64 against 96 (`python -m eval.sweep --set stereo_disparities=64`, the 24 with GT priors, whose
    # nearest true disparity is 54 px): SGM alone 67 -> 55 ms (a throwaway timing), slam_bench in turn 8.9 /
    # 8.7 -> 8.7 / 8.1 frames/s (within the machine's noise); IDF1 median 0.920 -> 0.951 (targets at
    # the left edge measured), ATE median 3.7 -> 3.6 mm, but target RMSE median / mean
    # 0.361 / 0.515 -> 0.417 / 0.619 m: parked targets' heading searches settle elsewhere on the few
    # pixels that change (README, session 30). Left at 96, so that earlier figures stay comparable.
    stereo_disparities: int = 96
    # SGM matched with `stereo_disparities` black columns added on the left (SGMParams.pad_left):
    # depth in the leftmost columns too, wherever the right camera sees the point. Session 30, the
    # 24 with GT priors: ATE median 3.7 -> 2.8 mm, IDF1 median 0.920 -> 0.972, target RMSE median /
    # mean 0.361 / 0.515 -> 0.492 / 0.590 m (more rows, at the left edge, and parked targets'
    # headings; README); learned priors with padded depth (`bfm priors --stereo-pad-left`), all 24:
    # IDF1 0.786 -> 0.833, target RMSE 0.649 / 0.808 -> 0.688 / 0.828 m (better on 16). Off.
    stereo_pad_left: bool = False
    # each flow-guided match moved to where Lucas-Kanade (9x9 px, one level) puts it, started at the
    # flow's (or the snapped keypoint's) position (frontend.klt_refine): DIS flow is smooth by
    # design and left the learned-priors trajectory of the CI gate's `default` 0.37 % short. ATE,
    # off -> on, learned priors (the shipped model): default 0.055 / 0.040 -> 0.022 / 0.031 m (seeds
    # 0, 10), urban 0.012 -> 0.009, air-threat 0.083 / 0.212 -> 0.078 / 0.143 (seeds 10, 11), but
    # convoy 0.006 -> 0.014; GT priors, the evaluation set, median (worst): air-threat 0.150 (0.235)
    # -> 0.134 (0.175), urban 0.012 (0.029) -> 0.011 (0.014), default 0.011 (0.013) -> 0.011 (0.017),
    # convoy 0.010 (0.023) -> 0.011 (0.013)
    klt_refine: bool = True
    # Three parts that take the frame-to-frame motion from biased to unbiased at the millimetre
    # level (session 10): with ground-truth depth and flow the steps had still come out 0.2-0.3 %
    # short on convoy seed 12, because 5 % of the points, on silhouettes, erred by 0.1-0.4 px and
    # all were RANSAC inliers. ATE (m), GT priors, median over seeds 10-12 (`bfm bench --seeds 10
    # 11 12 --frames 60`, runs/bench/s10-ablations, before the Gauss-Newton loops were sped up;
    # with them, runs/bench/s10-seeds-final, 0.007 / 0.010 / 0.005 / 0.062), default / urban /
    # convoy / air-threat: all three 0.007 / 0.008 / 0.004 / 0.061; without the inlier rule 0.011 /
    # 0.012 / 0.009 / 0.068; without the warp 0.009 / 0.008 / 0.004 / 0.067; without the keypoint
    # stereo 0.006 / 0.009 / 0.004 / 0.166; without any of them (session 9) 0.011 / 0.010 / 0.009 /
    # 0.156.
    # the pose's inliers: within this many robust sigmas of the first fit (frontend.pnp); 0 = the
    # RANSAC threshold reproj_px alone
    inlier_sigmas: float = 3.0
    # klt_refine compares each window through the local affine map of the flow (frontend.klt_refine)
    klt_warp: bool = True
    # each keypoint's depth from its own sub-pixel stereo match (perception/stereo/refine.py,
    # refine_point_depth) instead of the depth map's pixel
    point_stereo: bool = True
    map_every: int = 5
    map_voxel_m: float = 0.25  # one static map point per voxel of this size
    # GTSAM sliding window: measured it helps far-range views (air-threat ATE 0.69 -> 0.42 m, 0.18 m
    # with --imu tight) but not near ones (default 0.023 -> 0.034 m; README), so it is opt-in
    backend: str = "none"  # none | window
    window: int = 15
    seed: int = 0

    def resolved(self) -> SlamConfig:
        if self.mode not in ("full", "static"):
            raise ValueError(f"mode must be full or static, got {self.mode!r}")
        if self.backend not in ("window", "none"):
            raise ValueError(f"backend must be window or none, got {self.backend!r}")
        if self.imu not in ("loose", "tight", "off"):
            raise ValueError(f"imu must be loose, tight or off, got {self.imu!r}")
        for name in (
            "target_lag",
            "reid_frames",
            "min_hits",
            "young_max_gap_s",
            "airborne_height_m",
            "flow_heading_hits",
            "target_gate",
            "min_target_px",
            "imu_gate_px",
            "imu_max_jump_m",
            "inlier_sigmas",
            "mask_margin_px",
            "static_lag",
            "flip_views",
            "flip_margin",
            "reflect_margin",
            "reflect_min_range_m",
            "tank_front_cos",
            "research_growth",
            "research_growth_tank",
            "body_depth_weight",
            "heading_shape_range_m",
            "rebase_var",
            "rotation_depth_m",
            "landmark_across_sigma_m",
        ):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must be >= 0 (0 turns it off), got {getattr(self, name)}")
        try:
            SGMParams(num_disparities=self.stereo_disparities)
        except ValueError as e:
            raise ValueError(f"stereo_disparities (SGM's range, px): {e}") from None
        if self.far_depth_m < self.max_depth_m:
            raise ValueError(
                f"far_depth_m ({self.far_depth_m}) must be >= max_depth_m ({self.max_depth_m}); "
                "equal to it turns the far-point fallback off"
            )
        for name in (
            "target_accel_sigma",
            "target_speed_sigma",
            "target_accel_sigma_air",
            "target_speed_sigma_air",
            "unrefined_disparity_sigma_px",
            "body_disparity_scale",
            "flip_max_cost",
            "gyro_bias_rot_scale",
        ):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.imu_velocity_gain <= 1:
            raise ValueError(f"imu_velocity_gain must be in (0, 1], got {self.imu_velocity_gain}")
        if not 0 <= self.min_detection_score <= 1:
            raise ValueError(
                f"min_detection_score must be in [0, 1] (0 = every detection), got {self.min_detection_score}"
            )
        if self.max_target_range_m < 0:
            raise ValueError(f"max_target_range_m must be >= 0 (0 = no limit), got {self.max_target_range_m}")
        if self.mode == "static":
            return SlamConfig(**{**asdict(self), "imu": "off", "use_flow": False, "use_masks": False})
        if self.body_yaws < 1:
            raise ValueError(f"body_yaws must be >= 1, got {self.body_yaws}")
        if not np.isfinite(self.heading_phase_deg):
            raise ValueError(f"heading_phase_deg must be a finite angle (deg), got {self.heading_phase_deg}")
        if self.imu == "tight" and self.backend != "window":
            return SlamConfig(**{**asdict(self), "backend": "window"})  # the IMU factors live in the window
        return self


@dataclass
class FrameEstimate:
    """What SLAM knows after frame k: the camera pose T_world_cam0, whether visual tracking was
    lost (the IMU or constant velocity carried the pose), and the targets seen in the frame
    ({"id", "class_id", "position", "velocity", "moving"}, world frame, metres and m/s)."""

    frame: int
    t_ns: int
    T_world_cam0: np.ndarray
    lost: bool
    targets: list[dict]


@dataclass
class Prepared:
    """DynamicSLAM.prepare's result: one frame's work that needs no earlier frame."""

    depth: np.ndarray  # stereo depth (m, 0 = none)
    labels: np.ndarray | None  # the priors' instance image, None without masks
    feats: fe.Features  # ORB keypoints with their keypoint-stereo depth (track ids not yet given)
    masks: dict[int, np.ndarray]  # instance masks by tag
    object_depth: np.ndarray | None  # depth with the targets' refined disparity planes (None: not yet)
    refined: set[int]  # tags whose depth is the refined plane
    timing: dict[str, float]  # ms per stage


class DynamicSLAM:
    """The SLAM state. Offline: ``DynamicSLAM(seq.meta, cfg, imu=seq.imu()).run(seq, priors)``.
    Online (frame by frame, e.g. in the closed loop): ``add_imu`` the samples as they arrive,
    then ``step(left, right, t_ns, priors, flow_prev)`` per frame; ``write`` the run output."""

    def __init__(self, meta: fmt.Meta, cfg: SlamConfig, feed=None, imu: dict[str, np.ndarray] | None = None):
        self.meta, self.cfg = meta, cfg.resolved()
        self.feed = feed  # perception.feed.FeedServer: one JSON line per frame to subscribers
        self.K = meta.K
        self.stereo = self._new_stereo()
        self.orb = cv2.ORB_create(nfeatures=self.cfg.orb_features)
        self.T_cam_body = inv_T(meta.T_body_cam0)
        self.X: list[np.ndarray] = []  # T_world_cam0 per frame
        self.t_ns: list[int] = []
        self.lost: list[int] = []
        self.imu_refusals = 0  # visual motions refused by the IMU's prediction (_track)
        self.timing = defaultdict(list)
        self.tracker = Tracker()
        self.rows = RowLog()
        self.reids = 0  # tracks taken up again after a loss (_reidentify)
        self.smoother = LagSmoother(self.cfg.target_lag) if self.cfg.target_lag > 0 else None
        across = self.cfg.landmark_across_sigma_m
        self.landmarks = StaticLandmarks(across) if across > 0 and self.smoother is not None else None
        self.map_pts: list[np.ndarray] = []
        self.imu_on = self.cfg.imu != "off"
        noise = meta.raw.get("imu_noise", {})
        self.tight = self.cfg.imu == "tight"
        if self.imu_on:
            self.imu = ImuStream(imu if imu is not None else {c: np.zeros(0) for c in fmt.IMU_COLUMNS})
            self.params = preint_params(noise)
        self.bias = None
        self._bias_P = None  # loose mode's gyro bias covariance ((rad/s)^2), once estimated
        if self.tight:
            import gtsam

            self.cparams = combined_params(noise)
            self.bias = gtsam.imuBias.ConstantBias()
        self.imu_ready = False
        self.v = np.zeros(3)
        self.pims: list = []
        self.init_start = 0
        self.assoc: dict[int, dict] = {}  # frame -> {tag: Track} of the last two frames
        self._refined: set[int] = set()  # tags of this frame whose depth is the refined mask disparity
        self._masks: dict[int, np.ndarray] = {}  # this frame's instance masks by tag
        self._sgm_depth: np.ndarray | None = None  # this frame's stereo depth before the targets' planes
        self._lr: tuple[np.ndarray, np.ndarray] | None = None  # this frame's images (_split_merged)
        self.split_masks = 0  # masks parted between two tracks (_split_merged)
        self.restarted = 0  # young tracks started again (SlamConfig.young_restart, young_max_gap_s)
        self.aloft = 0  # tracks given an aircraft class for flying (SlamConfig.airborne_height_m)
        self._ground: tuple[int, np.ndarray] = (-1, np.zeros((0, 3)))  # (frame, its map points) (_height_above_ground)
        self.next_landmark = 0
        self.window = None
        if self.cfg.backend == "window":
            sig = (noise.get("gyro_bias_init_rad_s", 2e-3), noise.get("accel_bias_init_m_s2", 0.03))
            self.window = WindowSmoother(
                self.K, meta.baseline_m, self.cfg.window, T_body_cam=meta.T_body_cam0, imu=self.tight, bias_sigma=sig
            )
        self._window_v = False  # the window estimated this frame's velocity (tight mode)
        self._window_pts: set[int] = set()  # dynamic point ids handed to the window last frame
        self.imu_windows = 0  # window optimisations that held IMU factors
        self.moving: dict[int, list[bool]] = defaultdict(list)  # track id -> recent moving tests
        self.object_velocity: dict[int, tuple] = {}  # track id -> (velocity, sigma) of its last motion
        self.offsets = load_offsets(self.cfg.class_offsets) if self.cfg.class_offsets else {}
        self.templates = load_templates(self.cfg.body_templates) if self.cfg.body_templates else {}
        self.body_fits = 0  # target measurements placed by the body fit
        self.flow_velocity: dict[int, np.ndarray | None] = {}  # young track id -> its last scene flow's velocity
        self.gated = 0  # position measurements refused by the innovation gate
        self.flips = 0  # settled headings turned half round by the views since (flip_views)
        self.reflected = 0  # of those, the ones mirrored across the ray instead (flip_reflect)
        self.researched = 0  # settled headings a search on a grown mask changed (research_growth)
        self.rebased = 0  # of those, the ones whose filters forgot their places (rebase_var)
        self._t_s = 0.0  # this frame's time since the first (s)
        self._body_ms = 0.0
        self._prev: dict | None = None
        self._seconds = 0.0

    # ------------------------------------------------------------------ helpers
    def _new_stereo(self) -> SGMStereo:
        return SGMStereo(
            self.K[0, 0],
            self.meta.baseline_m,
            SGMParams(num_disparities=self.cfg.stereo_disparities, pad_left=self.cfg.stereo_pad_left),
            subpixel="default" if self.cfg.stereo_subpixel else None,
        )

    def _tic(self):
        return time.perf_counter()

    def _toc(self, name, t):
        self.timing[name].append(1000 * (time.perf_counter() - t))

    def _align_world(self, A: np.ndarray) -> None:
        self.X = [A @ x for x in self.X]
        if self.window is not None:
            for f in self.window.frames:
                f.X = A @ f.X
                if f.v is not None:
                    f.v = A[:3, :3] @ f.v
        for t in self.tracker.tracks.values():
            if t.filter is not None:
                R6 = np.kron(np.eye(2), A[:3, :3])
                t.filter.x = R6 @ t.filter.x
                t.filter.P = R6 @ t.filter.P @ R6.T
        if self.smoother is not None:
            self.smoother.transform(np.kron(np.eye(2), A[:3, :3]))
        if self.landmarks is not None:
            self.landmarks.transform(A[:3, :3])
        self.rows.rotate(A[:3, :3])
        self.map_pts = [P @ A[:3, :3].T for P in self.map_pts]

    # ------------------------------------------------------------------ the loop
    def run(
        self,
        seq: fmt.Sequence,
        priors: PriorsSource | None,
        progress: bool = True,
        on_frame=None,
        read_ahead: int = 2,
        limit: int | None = None,
    ) -> dict:
        """Every frame of a sequence in order; returns {"frames", "lost", "seconds", "fps"}.

        read_ahead: frames ahead of the one being tracked (0 or False: none). A reader thread
        reads the frames in order (images, priors) and a worker thread does their ``prepare``
        work in order (stereo depth, features and their keypoint stereo, with its own SGM and
        ORB), a three-stage pipeline: with 2 ahead, frame k+2 is read while k+1 is prepared and k
        tracked, so SGM, ORB and the PNG decoding, which release the GIL, use the second core.
        (With the targets' stereo on the worker too it was the slower one, by ~35 ms a frame; with
        two workers the GIL slowed the tracking more than they gained: slam_bench on 300 frames.)
        The results are the same bytes as without; the frames/s then counts the time spent
        waiting for the pipeline too.
        on_frame(k): called after each frame (slam_bench samples memory); limit: only the first
        frames."""
        n = min(seq.n, limit) if limit else seq.n
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=n, unit="frame", desc=f"slam {self.cfg.mode}", file=sys.stderr)

        def read(k):
            t = self._tic()
            left, right = seq.rgb(k), seq.rgb(k, 1)
            pri = priors.get(k) if priors is not None else None
            self._toc("read", t)
            return left, right, pri

        ahead = min(int(read_ahead), n) if n > 1 else 0
        local = threading.local()

        def work(read_future):
            left, right, pri = read_future.result()
            if not hasattr(local, "stereo"):  # OpenCV's matchers keep buffers: one per thread
                local.stereo, local.orb = self._new_stereo(), cv2.ORB_create(nfeatures=self.cfg.orb_features)
            return left, right, pri, self.prepare(left, right, pri, stereo=local.stereo, orb=local.orb, targets=False)

        reader = workers = None
        queue: deque = deque()
        cv_threads = cv2.getNumThreads()
        if ahead:
            from concurrent.futures import ThreadPoolExecutor

            # SGM's own parallel loop took the tracking thread's core: with OpenCV on one thread the
            # pipeline ran 10.6 / 11.0 against 10.3 / 10.3 frames/s (slam_bench, 300 frames)
            cv2.setNumThreads(1)

            reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="slam-read")
            workers = ThreadPoolExecutor(max_workers=1, thread_name_prefix="slam-prepare")

        def submit(k):
            queue.append(workers.submit(work, reader.submit(read, k)))

        try:
            for k in range(ahead):
                submit(k)
            for k in range(n):
                if not ahead:
                    left, right, pri = read(k)
                    prepared = None
                else:
                    t = self._tic()
                    left, right, pri, prepared = queue.popleft().result()
                    wait = time.perf_counter() - t
                    self.timing["wait"].append(1000 * wait)
                    self._seconds += wait  # the workers' stereo, where it is the bottleneck, counts
                    if k + ahead < n:
                        submit(k + ahead)
                self.step(left, right, int(seq.t_ns[k]), pri, prepared=prepared)
                if on_frame is not None:
                    on_frame(k)
                if bar is not None:
                    bar.update(1)
        finally:
            for pool in (workers, reader):
                if pool is not None:
                    pool.shutdown(wait=True, cancel_futures=True)
            cv2.setNumThreads(cv_threads)
        if bar is not None:
            bar.close()
        return self.result()

    def result(self) -> dict:
        n = len(self.X)
        return {"frames": n, "lost": self.lost, "seconds": self._seconds, "fps": n / max(self._seconds, 1e-9)}

    def add_imu(self, t_ns, gyro, accel) -> None:
        """Append IMU samples (int64 ns, rad/s, m/s^2; rows in time order) for the frames to come."""
        if self.imu_on:
            self.imu.extend(np.asarray(t_ns, np.int64), np.asarray(gyro, float), np.asarray(accel, float))

    def prepare(
        self,
        left: np.ndarray,
        right: np.ndarray,
        pri: FramePriors | None,
        depth: np.ndarray | None = None,
        stereo: SGMStereo | None = None,
        orb=None,
        targets: bool = True,
    ) -> Prepared:
        """The work on one frame that needs nothing of the frames before: stereo depth (unless the
        priors or the caller give it), ORB features with their keypoint stereo, the instance masks
        and the targets' disparity planes. ``run`` does it for frame k+1 on its read-ahead thread
        while frame k is tracked; stereo, orb: that thread's own (default: this object's);
        targets=False leaves the targets' stereo to ``step``."""
        cfg = self.cfg
        pri = self._confident(pri)
        stereo, orb = stereo or self.stereo, orb or self.orb
        timing = defaultdict(float)
        if pri is not None and pri.depth_m is not None:
            depth = pri.depth_m
        elif depth is None:
            t = self._tic()
            depth = stereo(left, right)
            timing["stereo"] = 1000 * (time.perf_counter() - t)
        labels = pri.instance if (pri is not None and cfg.use_masks) else None
        t = self._tic()
        feats = fe.extract(left, depth, labels, orb, cfg.mask_margin_px)
        if cfg.point_stereo and feats.gray is not None:
            right_gray = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
            fb = self.K[0, 0] * self.meta.baseline_m
            feats.depth = refine_point_depth(feats.gray, right_gray, feats.uv, feats.depth, depth, fb)
        timing["features"] = 1000 * (time.perf_counter() - t)
        f = Prepared(depth, labels, feats, {}, None, set(), dict(timing))
        if targets:
            self._target_stereo(f, left, right, pri)
        return f

    def _confident(self, pri: FramePriors | None) -> FramePriors | None:
        """pri with only its detections of score >= min_detection_score (the same object when all
        are, so a second call costs nothing)."""
        t = self.cfg.min_detection_score
        if pri is None or t <= 0 or all(float(d.get("score", 1.0)) >= t for d in pri.detections):
            return pri
        kept = [d for d in pri.detections if float(d.get("score", 1.0)) >= t]
        return replace(pri, detections=kept)

    def _target_stereo(self, f: Prepared, left: np.ndarray, right: np.ndarray, pri: FramePriors | None) -> None:
        """f's instance masks and the depth with the targets' disparity planes."""
        f.object_depth = f.depth
        if f.labels is None or pri is None:
            return
        t = self._tic()
        every = {int(d["id"]): f.labels == int(d["id"]) for d in pri.detections}
        f.masks = {i: m for i, m in every.items() if m.any()}
        if pri.target_depth_m is not None:  # an error-budget oracle (priors.OraclePriors)
            f.object_depth = f.depth.copy()
            for m in f.masks.values():
                known = m & (pri.target_depth_m > 0)
                f.object_depth[known] = pri.target_depth_m[known]
            f.refined = set(f.masks)
        elif self.cfg.object_stereo:
            fb = self.K[0, 0] * self.meta.baseline_m
            f.object_depth, f.refined = refine_mask_depth(f.depth, left, right, f.masks, fb)
        f.timing["object stereo"] = 1000 * (time.perf_counter() - t)

    def step(
        self,
        left: np.ndarray,
        right: np.ndarray,
        t_ns: int,
        pri: FramePriors | None,
        flow_prev: np.ndarray | None = None,
        depth: np.ndarray | None = None,
        prepared: Prepared | None = None,
    ) -> FrameEstimate:
        """Process the next frame. pri: its priors (instance masks, detections, optionally depth);
        flow_prev: the flow from the previous frame to this one where the caller only learns it
        now (online); offline it is the previous frame's ``pri.flow``. depth: this frame's stereo
        depth (m) where the caller has computed it already; else the priors' depth or, without
        one, SGM here. prepared: ``prepare``'s result for this frame (``run``'s read-ahead thread
        computes it), which supersedes depth."""
        cfg = self.cfg
        pri = self._confident(pri)
        k = len(self.X)
        if self.t_ns and t_ns <= self.t_ns[-1]:
            raise ValueError(f"frame {k}: t_ns {t_ns} is not after the previous frame's {self.t_ns[-1]}")
        self.t_ns.append(int(t_ns))
        prev = self._prev
        if prev is not None and flow_prev is not None:
            prev["flow"] = flow_prev
        t0 = self._tic()
        f = prepared if prepared is not None else self.prepare(left, right, pri, depth)
        if f.object_depth is None:
            self._target_stereo(f, left, right, pri)
        depth, labels, feats = f.depth, f.labels, f.feats
        for name, ms in f.timing.items():
            self.timing[name].append(ms)
        feats.track = np.arange(self.next_landmark, self.next_landmark + len(feats.uv))  # new until matched
        self.next_landmark += len(feats.uv)
        t = self._tic()
        X = self._first_pose(t_ns) if k == 0 else self._track(k, prev, feats)
        self.X.append(X)
        self._toc("pose", t)
        if self.window is not None:
            t = self._tic()
            self._smooth(k, feats)
            self._toc("backend", t)
        if self.imu_on and k > 0:
            self._imu_update(k)
        t = self._tic()
        if labels is not None and pri is not None:
            odepth, self._refined, self._masks = f.object_depth, f.refined, f.masks
            self._sgm_depth, self._lr = f.depth, (left, right)
            self._objects(k, pri, labels, odepth, prev)
            depth = odepth  # the next frame's scene flow starts from the targets' refined depth
            if self.window is not None and cfg.object_motion:
                self._window_objects(k, prev, feats)
        self._toc("objects", t)
        if labels is not None and pri is not None:
            self.timing["body fit"].append(self._body_ms)  # part of "objects"
            self._body_ms = 0.0
        self._prev = {
            "feats": feats,
            "depth": depth,
            "labels": labels,
            "masks": self._masks if labels is not None else {},
            "flow": pri.flow if pri is not None else None,
            "dets": pri.detections if pri is not None else [],
        }
        if self.imu_on:
            self.imu.drop_before(self.t_ns[-1])  # the window of samples stays bounded online
        self._toc("total", t0)
        self._seconds += time.perf_counter() - t0
        est = self.estimate(k)
        if self.feed is not None:
            self._publish(est)
        return est

    def estimate(self, k: int) -> FrameEstimate:
        targets = [
            {
                "id": int(r[2]),
                "class_id": int(self.tracker.tracks[r[2]].class_id),
                "position": [float(x) for x in r[4:7]],
                "velocity": [float(x) for x in r[7:10]],
                "moving": bool(r[10]),
            }
            for r in self.rows.last(k)
            if self.tracker.tracks[r[2]].hits >= self.cfg.min_hits
        ]
        return FrameEstimate(k, self.t_ns[k], self.X[k], k in self.lost, targets)

    def _track(self, k: int, prev: dict, feats: fe.Features) -> np.ndarray:
        cfg = self.cfg
        X_prev = self.X[-1]
        p = prev["feats"]
        static_tags = {0} | self._static_tags(k - 1)
        static = np.isin(p.tag, list(static_tags)) & (p.depth > 0.5)
        near_limit = cfg.max_depth_m
        if (static & (p.depth < near_limit)).sum() < FAR_FALLBACK_INLIERS * cfg.min_inliers:
            # a high or open view where nearly all the ground is far: the far points join. Their
            # depth is poor, but the image motion of a point 100 m away hardly depends on it
            near_limit = cfg.far_depth_m
        sel = static & (p.depth < max(near_limit, cfg.rotation_depth_m))
        sub = fe.Features(p.uv[sel], p.desc[sel], p.depth[sel], p.tag[sel], p.track[sel])
        if cfg.use_flow and prev["flow"] is not None:
            idx, uv, cur_idx = fe.flow_matches(sub, feats, prev["flow"])
            if cfg.klt_refine and p.gray is not None and feats.gray is not None:
                warp = np.eye(2) + fe.flow_jacobian(prev["flow"], sub.uv[idx]) if cfg.klt_warp else None
                uv, tracked = fe.klt_refine(p.gray, feats.gray, sub.uv[idx], uv, warp=warp)
                # a point LK could not follow keeps the flow's (or the snapped keypoint's) place,
                # unrefined: it stays out of the pose (24 GT-priors sequences: mean ATE 18.4 ->
                # 13.5 mm; README, session 16)
                idx, uv, cur_idx = idx[tracked], uv[tracked], cur_idx[tracked]
        else:
            idx, uv, cur_idx = fe.descriptor_matches(sub, feats)
        P = fe.backproject(self.K, sub.uv[idx], sub.depth[idx]) if len(idx) else np.zeros((0, 3))
        guess, prior = self._predict(k)
        if self.imu_ready and cfg.imu_gate_px > 0 and len(P):
            # the IMU's prediction places every static point to a pixel or two: a match it misses by
            # more than the gate is a moving point the masks missed (or a wrong match)
            near = fe.reprojection_errors(self.K, P, uv, guess) < cfg.imu_gate_px
            if near.sum() >= max(cfg.min_inliers, 0.3 * len(P)):
                idx, uv, cur_idx, P = idx[near], uv[near], cur_idx[near], P[near]
        close = P[:, 2] < near_limit
        T, inl_close = fe.pnp(
            self.K, P[close], uv[close], guess, cfg.reproj_px, seed=cfg.seed + k, inlier_sigmas=cfg.inlier_sigmas
        )
        if T is None or inl_close.sum() < cfg.min_inliers:
            self.lost.append(k)
            return X_prev @ inv_T(guess)
        inl = np.zeros(len(P), bool)
        inl[close] = inl_close
        if not close.all():  # the far points that agree with the close points' motion refine it
            tau = fe.inlier_threshold(
                fe.reprojection_errors(self.K, P[close][inl_close], uv[close][inl_close], T),
                cfg.inlier_sigmas,
                cfg.reproj_px,
            )
            inl[~close] = fe.reprojection_errors(self.K, P[~close], uv[~close], T) < tau
            if inl[~close].any():
                T = fe.refine_lm(self.K, P[inl], uv[inl], T)
        T_vision = T  # the motion vision alone gives, before the IMU's prior pulls it
        if prior is not None:
            T = fe.refine_lm(self.K, P[inl], uv[inl], T, prior=prior)
        if self.imu_ready and cfg.imu_max_jump_m > 0 and (k - 1) not in self.lost:
            # a visual motion the IMU cannot have made (a moving target's points won the fit) is
            # refused: the frame counts as lost and the IMU carries it. Never twice running, so
            # that a wrong prediction cannot lock vision out
            if float(np.linalg.norm((inv_T(T) @ guess)[:3, 3])) > cfg.imu_max_jump_m:
                self.lost.append(k)
                self.imu_refusals += 1
                return X_prev @ inv_T(guess)
        if self.imu_on and not self.tight and cfg.gyro_bias and (k - 1) not in self.lost:
            self._observe_gyro_bias(k, T_vision, P[inl], uv[inl])
        X = X_prev @ inv_T(T)
        # inlier matches continue their landmark's track where the keypoint they snapped to is the
        # point Lucas-Kanade followed: flow_matches snaps to any keypoint within 2.5 px whose
        # descriptor agrees, often another corner, and the back end's landmarks then joined two
        # points (--backend window, air-threat GT priors, ATE 127-345 -> 18-73 mm)
        ok = inl & (cur_idx >= 0)
        ok[ok] = np.linalg.norm(uv[ok] - feats.uv[cur_idx[ok]], axis=1) < TRACK_SNAP_PX
        feats.track[cur_idx[ok]] = sub.track[idx[ok]]
        if k % cfg.map_every == 0:
            self.map_pts.append(P[inl] @ X_prev[:3, :3].T + X_prev[:3, 3])
            if len(self.map_pts) > 20:  # the map stays bounded by the area seen, not the run length
                self.map_pts = [voxel_filter(np.concatenate(self.map_pts), cfg.map_voxel_m)]
        return X

    def _publish(self, est: FrameEstimate) -> None:
        from perception.feed import frame_message

        self.feed.publish(frame_message(est.frame, est.t_ns, est.T_world_cam0, est.targets))

    def _smooth(self, k: int, feats: fe.Features) -> None:
        """Add frame k to the sliding window, optimise, take the refined poses."""
        cfg = self.cfg
        # background only: the moving test of this frame's targets has not run yet
        sel = (feats.depth > 0.5) & (feats.depth < cfg.max_depth_m) & (feats.tag == 0)
        obs = [
            (int(i), float(u), float(v), float(z))
            for i, (u, v), z in zip(feats.track[sel], feats.uv[sel], feats.depth[sel], strict=True)
        ]
        lost = k in self.lost
        wf = WindowFrame(k, self.X[k].copy(), obs, (0.5, 0.05) if lost else (0.05, 0.01))
        if self.tight and self.imu_ready and k > 0:
            wf.pim = self.imu.preintegrate(self.cparams, self.t_ns[k - 1], self.t_ns[k], self.bias)
            _, wf.v = predict(wf.pim, self.X[k - 1] @ self.T_cam_body, self.v, self.bias)
            wf.bias = self.bias
            prev = self.window.frames[-1] if self.window.frames else None
            wf.fresh = prev is None or prev.v is None
        self.window.add(wf)
        refined = self.window.optimize()
        for kk, Xr in refined.items():
            self.X[kk] = Xr
        self._window_v = bool(refined) and wf.v is not None
        self.imu_windows += int(bool(refined) and self.window.imu_factors > 0)
        if self._window_v:
            self.v, self.bias = wf.v, wf.bias

    def _first_pose(self, t_ns: int) -> np.ndarray:
        """T_world_cam0 of the first frame: at the origin, with the world's z up along the
        accelerometer's specific force at t_ns (its last sample by then, as online: gravity while
        the agent does not accelerate hard). The bodies and offsets then see the world's up from
        the start instead of after the visual-inertial initialisation, which refines it. Target
        RMSE, GT priors, 60 frames, the camera's frame as the first pose -> this: default 0.70 ->
        0.32 m, convoy 0.47 -> 0.40 m, urban 1.60 -> 1.51 m, air-threat 3.31 -> 3.45 m (its
        targets, 90-160 m away, move with the stereo noise). Without the IMU: the camera's frame."""
        if not self.imu_on or len(self.imu.t) == 0:
            return np.eye(4)
        i = int(np.searchsorted(self.imu.t, t_ns, side="right")) - 1  # the last sample by t_ns
        if i < 0:
            return np.eye(4)
        f = self.imu.a[i]
        n = float(np.linalg.norm(f))
        if not 0.5 * 9.81 < n < 1.5 * 9.81:
            return np.eye(4)
        R_wb = gravity_alignment(-f)[:3, :3]  # at rest the specific force is -gravity
        return make_T(R_wb @ self.meta.T_body_cam0[:3, :3], np.zeros(3))

    def _predict(self, k: int):
        """(guess of T_ck_ck-1, the IMU's prior on it: (T, 6x6 information on (rho, phi)) or None).
        Once the IMU is initialised (gravity, velocity) it predicts the whole motion; before, the
        gyro alone predicts the rotation (it needs neither) and the translation keeps the
        constant-velocity guess with no information."""
        cfg = self.cfg
        X_prev = self.X[-1]
        # constant velocity: camera k-1 -> k moves as camera k-2 -> k-1 did
        guess = inv_T(self.X[-1]) @ self.X[-2] if len(self.X) >= 2 else np.eye(4)
        if not self.imu_on or len(self.imu.t) == 0:
            return guess, None
        pim = self._preintegrated(k)
        info_rot = 1 / np.radians(cfg.imu_prior_sigma_deg) ** 2
        if self.imu_ready:
            T_wb, _ = predict(pim, X_prev @ self.T_cam_body, self.v, self.bias)
            T_pred = inv_T(T_wb @ inv_T(self.T_cam_body)) @ X_prev
            return T_pred, (T_pred, np.diag([1 / cfg.imu_prior_sigma_m**2] * 3 + [info_rot] * 3))
        R_cb = self.T_cam_body[:3, :3]
        guess = guess.copy()
        guess[:3, :3] = R_cb @ np.asarray(pim.deltaRij().matrix()).T @ R_cb.T
        return guess, (guess, np.diag([0.0] * 3 + [info_rot] * 3))

    def visual_rotation_cov(self, T_vision: np.ndarray, P: np.ndarray, uv: np.ndarray) -> np.ndarray | None:
        """Covariance (camera frame, rad^2) of the rotation of the visual motion T_vision (P's
        frame into the camera) from the pose's Gauss-Newton information at the pixel errors'
        robust scale, before ``gyro_bias_rot_scale`` (eval.bias_calibration measures that scale)."""
        Xc = P @ T_vision[:3, :3].T + T_vision[:3, 3]
        e = fe.reprojection_errors(self.K, P, uv, T_vision)
        sig_px = max(float(np.median(e)) / 1.1774, 0.02)  # per axis, from the norm's median
        J = fe.pixel_jacobian(self.K, Xc).reshape(-1, 6)
        try:
            return np.linalg.inv(J.T @ J / sig_px**2)[3:, 3:]
        except np.linalg.LinAlgError:
            return None

    def _observe_gyro_bias(self, k: int, T_vision: np.ndarray, P: np.ndarray, uv: np.ndarray) -> None:
        """Loose mode: a Kalman filter on the gyro's bias (constant plus its random walk), each
        frame's visual rotation a measurement of it. With the estimate b_hat in the preintegration,
        the gyro's rotation over the frame differs from the true one by about Exp(-(b - b_hat) dt).
        The measurement's covariance is the visual rotation's, from the pose's Gauss-Newton
        information at the pixel errors' robust scale (a far view's rotation, entangled with its
        translation, counts for little), plus the gyro's white noise over the frame."""
        import gtsam

        dt = (self.t_ns[k] - self.t_ns[k - 1]) * 1e-9
        if dt <= 0 or len(P) < self.cfg.min_inliers:
            return
        noise = self.meta.raw.get("imu_noise", {})
        if self._bias_P is None:
            self._bias_P = np.eye(3) * noise.get("gyro_bias_init_rad_s", 2e-3) ** 2
        self._bias_P = self._bias_P + np.eye(3) * noise.get("gyro_bias_random_walk_rad_s2_sqrt_hz", 2e-5) ** 2 * dt
        cov_rot = self.visual_rotation_cov(T_vision, P, uv)
        if cov_rot is None:
            return
        cov_rot = cov_rot * self.cfg.gyro_bias_rot_scale**2
        R_cb = self.T_cam_body[:3, :3]
        white = noise.get("gyro_noise_density_rad_s_sqrt_hz", 1.7e-4) ** 2 * dt
        R_meas = (R_cb.T @ cov_rot @ R_cb + np.eye(3) * white) / dt**2  # (rad/s)^2
        pim = self._preintegrated(k)
        dR_vision = R_cb.T @ T_vision[:3, :3].T @ R_cb  # body k-1 -> body k, as the gyro's deltaRij
        miss = -so3_log(np.asarray(pim.deltaRij().matrix()).T @ dR_vision) / dt  # b - b_hat (rad/s)
        S = self._bias_P + R_meas
        if float(miss @ np.linalg.solve(S, miss)) > CHI2_3DOF_999:  # a bad frame
            return
        G = self._bias_P @ np.linalg.inv(S)
        b_hat = np.zeros(3) if self.bias is None else np.asarray(self.bias.gyroscope())
        self.bias = gtsam.imuBias.ConstantBias(np.zeros(3), b_hat + G @ miss)
        self._bias_P = (np.eye(3) - G) @ self._bias_P

    def _preintegrated(self, k: int):
        """The IMU preintegrated over frames k-1 -> k (computed once per interval)."""
        if getattr(self, "_pim_k", None) != k:
            self._pim = self.imu.preintegrate(self.params, self.t_ns[k - 1], self.t_ns[k], self.bias)
            self._pim_k = k
        return self._pim

    def _imu_update(self, k: int) -> None:
        cfg = self.cfg
        t0, t1 = self.t_ns[k - 1], self.t_ns[k]
        pim = self._preintegrated(k)
        if not self.imu_ready:
            if k in self.lost:  # a lost frame's pose is a guess: the initialisation starts after it
                self.pims, self.init_start = [], k
                return
            self.pims.append(pim)  # interval i of the window is frames init_start + i -> + i + 1
            if len(self.pims) >= cfg.init_frames:
                Tb = [x @ self.T_cam_body for x in self.X[self.init_start :]]
                g, vel = init_gravity_velocity(Tb, self.pims)
                if abs(np.linalg.norm(g) - 9.81) < 0.1 * 9.81:
                    A = gravity_alignment(g)
                    self._align_world(A)
                    self.v = A[:3, :3] @ vel[-1]
                    self.imu_ready = True
                elif k > 4 * cfg.init_frames:
                    self.imu_on = False  # could not initialise: go on visual-only (run.json says so)
                else:
                    self.pims.pop(0)  # slide the initialisation window by one frame
                    self.init_start += 1
            return
        if self._window_v:  # tight mode: the window estimated the velocity with the IMU factors
            return
        T_wb0 = self.X[-2] @ self.T_cam_body
        T_wb1 = self.X[-1] @ self.T_cam_body
        T_pred, v_pred = predict(pim, T_wb0, self.v, self.bias)
        dt = (t1 - t0) * 1e-9
        self.v = v_pred + cfg.imu_velocity_gain * (T_wb1[:3, 3] - T_pred[:3, 3]) / dt

    def _window_objects(self, k: int, prev: dict | None, feats: fe.Features) -> None:
        """Carry the keypoints of moving targets from k-1 to k by the flow (same track only) and
        hand them to the window's frame k, which adds their e_mo / e_o terms at the next
        optimisation; refined object motions then come back in ``self.window.object_motions``."""
        cfg = self.cfg
        tag_track = {tag: tr.id for tag, tr in self.assoc.get(k, {}).items()}
        moving_tracks = {tid for tid, tests in self.moving.items() if tests and sum(tests[-3:]) * 2 > len(tests[-3:])}
        dyn_sel = np.array([tag_track.get(int(t)) in moving_tracks for t in feats.tag], bool)
        dyn_sel &= (feats.depth > 0.5) & (feats.depth < cfg.max_depth_m)
        if prev is not None and prev["flow"] is not None:
            p = prev["feats"]
            prev_track = {tag: tr.id for tag, tr in self.assoc.get(k - 1, {}).items()}
            psel = np.array([prev_track.get(int(t)) in moving_tracks for t in p.tag], bool)
            if psel.any() and dyn_sel.any():
                sub = fe.Features(p.uv[psel], p.desc[psel], p.depth[psel], p.tag[psel], p.track[psel])
                idx, _, cur_idx = fe.flow_matches(sub, feats, prev["flow"])
                for i, c in zip(idx, cur_idx, strict=True):
                    if c >= 0 and dyn_sel[c] and tag_track.get(int(feats.tag[c])) == prev_track.get(int(sub.tag[i])):
                        feats.track[c] = sub.track[i]  # the same physical point of the same target
        wf = self.window.frames[-1] if self.window.frames else None
        if wf is None or wf.k != k:
            return
        # at most cfg.object_points per target, those already in the window first (so that they link)
        chosen: dict[int, list[int]] = defaultdict(list)
        cand = np.flatnonzero(dyn_sel)
        cand = sorted(cand, key=lambda i: (int(feats.track[i]) not in self._window_pts, int(feats.track[i])))
        for i in cand:
            tid = tag_track[int(feats.tag[i])]
            if len(chosen[tid]) < cfg.object_points:
                chosen[tid].append(i)
        sel = [i for ids in chosen.values() for i in ids]
        self._window_pts = {int(feats.track[i]) for i in sel}
        wf.dyn = [
            (int(feats.track[i]), tag_track[int(feats.tag[i])], *map(float, feats.uv[i]), float(feats.depth[i]))
            for i in sel
        ]
        dt = (self.t_ns[k] - self.t_ns[k - 1]) * 1e-9 if k > 0 else 0.1
        for tid in {d[1] for d in wf.dyn}:
            f = self.tracker.tracks[tid].filter
            if f is not None:  # a constant-velocity guess of the motion
                wf.motion_guess[tid] = np.eye(4)
                wf.motion_guess[tid][:3, 3] = f.velocity * dt

    def _object_velocity(self, pts, dt: float):
        """(velocity m/s, sigma) of a moving target from its SE(3) motion over the last interval
        (object_motion, eq. 5-6): the motion of its inlier points' centroid; None if no motion fits."""
        P0, P1 = pts
        z = float(np.median(np.linalg.norm(P1 - self.X[-1][:3, 3], axis=1)))
        sigma_z = z * z * 0.25 / (self.K[0, 0] * max(self.meta.baseline_m, 1e-6))
        fit = object_motion(P0, P1, threshold_m=max(0.5, 2.0 * sigma_z), rng=np.random.default_rng(len(self.X)))
        if fit is None:
            return None
        H, inl = fit
        c = P0[inl].mean(0)
        v = (H[:3, :3] @ c + H[:3, 3] - c) / dt
        spread = np.std(P1[inl] - P0[inl], axis=0).max()
        return v, 0.3 + spread / np.sqrt(min(int(inl.sum()), 20)) / dt

    def _static_tags(self, k: int) -> set[int]:
        """Tags of frame k whose track was last tested static (their points may help the pose)."""
        out = set()
        for tag, track in self.assoc.get(k, {}).items():
            tests = self.moving.get(track.id, [])
            if tests and not any(tests[-3:]):
                out.add(tag)
        return out

    def _objects(self, k: int, pri, labels: np.ndarray, depth: np.ndarray, prev: dict | None) -> None:
        cfg = self.cfg
        # moving test for the instances of k-1 (flow k-1 -> k, depth at both, poses at both)
        if prev is not None and prev["labels"] is not None and prev["flow"] is not None and k > 0:
            dt = (self.t_ns[k] - self.t_ns[k - 1]) * 1e-9
            prev_masks = prev.get("masks") or {}
            for tag, track in self.assoc.get(k - 1, {}).items():
                pm = prev_masks.get(tag)
                pts = scene_flow_points(
                    pm if pm is not None else prev["labels"] == tag, prev["depth"], depth, prev["flow"], self.K,
                    self.X[-2], self.X[-1],
                )  # fmt: skip
                if pts is None:
                    continue
                m, _ = scene_flow_moving(
                    None, None, None, None, self.K, self.X[-2], self.X[-1], cfg.moving_threshold_m,
                    cfg.moving_share, baseline_m=self.meta.baseline_m, points=pts,
                )  # fmt: skip
                if m is not None:
                    self.moving[track.id].append(bool(m))
                if m and track.hits < cfg.flow_heading_hits:
                    air = track.class_id in fmt.AIRCRAFT_CLASSES
                    v = flow_velocity(pts, dt, FLOW_MAX_SPEED_M_S["air" if air else "ground"])
                    self.flow_velocity[track.id] = v
                else:
                    self.flow_velocity.pop(track.id, None)
                if m and cfg.object_motion:
                    self.object_velocity[track.id] = self._object_velocity(pts, dt)
        if cfg.object_motion and self.window is not None and k > 1:  # the window's refined motions win
            dt = (self.t_ns[k - 1] - self.t_ns[k - 2]) * 1e-9
            for (tid, kk), H in self.window.object_motions.items():
                tr = self.tracker.tracks.get(tid)
                if kk == k - 1 and tr is not None and tr.filter is not None:
                    c = tr.filter.position
                    self.object_velocity[tid] = ((H[:3, :3] @ c + H[:3, 3] - c) / dt, 0.5)
        masks = self._masks  # this frame's instance masks (step)
        cls = {int(d["id"]): int(d["class_id"]) for d in pri.detections}
        oracle_R = {int(d["id"]): np.asarray(d["oracle_R_cam_obj"]) for d in pri.detections if "oracle_R_cam_obj" in d}
        assoc = self.tracker.associate(k, masks, prev["flow"] if prev is not None else None)
        t_s = self._t_s = (self.t_ns[k] - self.t_ns[0]) * 1e-9
        if cfg.split_merged:
            self._split_merged(k, t_s, assoc, masks, cls, depth)
        if cfg.reid_frames > 0:
            self._reidentify(k, t_s, assoc, masks, cls, depth)
        self.assoc = {k: assoc, k - 1: self.assoc.get(k - 1, {})}
        for tag, track in assoc.items():
            n_px = int(masks[tag].sum())
            track.votes[cls[tag]] += n_px if cfg.vote_by_pixels else 1
            if n_px < cfg.min_target_px:
                continue  # too few pixels to place it: the track keeps its vote, coasts on its filter
            if cfg.airborne_height_m > 0 and self.imu_on and track.filter is not None:
                self._check_aloft(track, masks[tag], depth)
            c = centroid(masks[tag], depth, self.K, self.X[-1], track.class_id)
            if c is None or not np.all(np.isfinite(c)):
                continue
            tests = self.moving.get(track.id, [])
            moving = int(sum(tests[-3:]) * 2 > len(tests[-3:])) if tests else 0
            vel = track.filter.velocity if (track.filter is not None and moving) else None
            fv = self.flow_velocity.get(track.id) if moving else None
            if fv is not None and track.hits < cfg.flow_heading_hits:
                vel = fv  # a young track's filter has no velocity yet: its scene flow's (flow_heading_hits)
            if self.offsets:
                c = corrected_centre(c, track.class_id, self.offsets, vel, self.X[-1][:3, 3])
            dist = float(np.linalg.norm(c - self.X[-1][:3, 3]))
            dsig = 0.08 if tag in self._refined else cfg.unrefined_disparity_sigma_px
            sigma = position_sigma_m(dist, self.K[0, 0], self.meta.baseline_m, disparity_sigma_px=dsig)
            cov = gate_cov = None
            tb = self._tic()
            R_co = oracle_R.get(tag)
            exact = getattr(pri, "target_depth_m", None) is not None  # an oracle's true depth (OraclePriors)
            planar = cfg.body_plane_depth and tag in self._refined and not exact  # the depth is one plane
            fit = self._body(track, masks[tag], depth, c, vel, bool(tests) and not any(tests[-3:]), R_co, planar)
            self._body_ms += 1000 * (time.perf_counter() - tb)
            if fit is not None:
                c = fit
                ray = c - self.X[-1][:3, 3]
                cov = body_covariance(
                    ray, self.K[0, 0], self.meta.baseline_m, dsig, n_px, exact, cfg.body_disparity_scale
                )
                # the gate keeps the noise as it was tuned with (scale 1): a parked target's fits
                # move by metres when its heading turns, and its track must take them
                gate_cov = body_covariance(ray, self.K[0, 0], self.meta.baseline_m, dsig, n_px, exact)
            elif not cfg.cut_centroids and cut_by_border(masks[tag]):
                continue
            if track.rebased and track.filter is not None:  # (set only with rebase_var > 0)
                track.filter.forget(cfg.rebase_var)  # before the gate: the new heading's place is let in
                self.rebased += 1
            track.rebased = False
            confirmed = track.hits >= cfg.min_hits
            stale = (
                cfg.young_max_gap_s > 0
                and not confirmed
                and track.filter is not None
                and t_s - track.filter.t > cfg.young_max_gap_s + 1e-6
            )
            if stale:  # a young track's measurements must come close together to confirm it
                self._restart_young(track)
            if cfg.target_gate > 0 and track.filter is not None and (confirmed or cfg.young_restart):
                _, xp, Pp = track.filter.predict(t_s)
                S = Pp[:3, :3] + (np.eye(3) * sigma**2 if gate_cov is None else gate_cov)
                y = c - xp[:3]
                if float(y @ np.linalg.solve(S, y)) > cfg.target_gate:
                    if confirmed:
                        self.gated += 1
                        continue  # the track coasts on its prediction
                    self._restart_young(track)  # a young track: its first masks were not this target's
            air = track.class_id in fmt.AIRCRAFT_CLASSES and (moving or not tests)  # a parked one stays put
            accel = cfg.target_accel_sigma_air if air else cfg.target_accel_sigma
            if track.filter is None:
                track.filter = CVFilter(c, sigma, accel, cfg.target_speed_sigma_air if air else cfg.target_speed_sigma)
            track.filter.q = accel**2  # the track's class vote and its moving tests may change
            track.filter.update(t_s, c, sigma, bool(moving) if tests else None, cov=cov)
            track.hits += 1
            vel = self.object_velocity.pop(track.id, None)
            if vel is not None and moving:
                track.filter.update_velocity(*vel)
            p, v = track.filter.position, track.filter.velocity
            rng = cfg.max_target_range_m
            far = rng > 0 and float(np.linalg.norm(p - self.X[-1][:3, 3])) > rng
            self.rows.append([k, self.t_ns[k], track.id, track.class_id, *p, *v, moving], far=far)
            track.young_rows = track.young_rows + [len(self.rows) - 1] if track.hits < cfg.min_hits else []
            if self.landmarks is not None:
                if tests and not moving:
                    ray = None if fit is None else c - self.X[-1][:3, 3]
                    self.landmarks.add(track.id, len(self.rows) - 1, c, cov, ray, track.yaw)
                else:
                    self.landmarks.close(track.id)
            if self.smoother is not None:
                hold = cfg.static_lag if (tests and not moving) else 0
                for row, x in self.smoother.add(track.id, len(self.rows) - 1, track.filter, hold):
                    self.rows.f[row] = x
        if self.smoother is not None:  # tracks past the gap never come back: their states are final
            gone = [tid for tid in self.smoother.hist if k - self.tracker.tracks[tid].last_frame > self.tracker.max_gap]
            for row, x in self.smoother.end(gone):
                self.rows.f[row] = x

    def _check_aloft(self, track, mask: np.ndarray, depth: np.ndarray) -> None:
        """Sets or clears ``track.aloft`` (SlamConfig.airborne_height_m) from its filter's height
        above the ground round it; leaves it where the map shows too little ground there."""
        if track.votes.most_common(1)[0][0] in fmt.AIRCRAFT_CLASSES:
            track.aloft = None  # its masks say it is an aircraft: their class stands
            return
        h = self._height_above_ground(track.filter.position)
        if h is None:
            return
        limit = self.cfg.airborne_height_m if track.aloft is None else self.cfg.airborne_height_m / 2
        if h <= limit:
            track.aloft = None
        elif track.aloft is None:
            track.aloft = self._aircraft_class(track, mask, depth)
            track.yaw, track.heading, track.research, track.flip = None, None, None, []  # the ground body's
            self.aloft += 1

    def _height_above_ground(self, p: np.ndarray) -> float | None:
        """p's height (m, world z up) above the static map's ground round it, or None where the map
        has fewer than AIRBORNE_GROUND_POINTS points within AIRBORNE_GROUND_RADIUS_M of it."""
        k = len(self.X)
        if self._ground[0] != k:  # the map's points, gathered once a frame
            self._ground = (k, np.concatenate(self.map_pts) if self.map_pts else np.zeros((0, 3)))
        G = self._ground[1]
        near = (G[:, 0] - p[0]) ** 2 + (G[:, 1] - p[1]) ** 2 < AIRBORNE_GROUND_RADIUS_M**2
        if int(near.sum()) < AIRBORNE_GROUND_POINTS:
            return None
        return float(p[2] - np.percentile(G[near, 2], AIRBORNE_GROUND_PERCENTILE))

    def _aircraft_class(self, track, mask: np.ndarray, depth: np.ndarray) -> int:
        """The aircraft class a flying track takes: the most voted among its votes, else the one
        whose body's height (its template's) is nearest its mask's (rows x depth / fy)."""
        voted = [c for c, _ in track.votes.most_common() if c in fmt.AIRCRAFT_CLASSES]
        if voted:
            return voted[0]
        bodies = {c: self.templates[c] for c in sorted(fmt.AIRCRAFT_CLASSES) if c in self.templates}
        z = depth[mask & (depth > 0)]
        if not bodies or len(z) == 0:
            return min(fmt.AIRCRAFT_CLASSES)
        rows = np.flatnonzero(mask.any(1))
        height = (rows[-1] - rows[0] + 1) * float(np.median(z)) / self.K[1, 1]
        return min(bodies, key=lambda c: abs(float(np.ptp(bodies[c].points[:, 2])) - height))

    def _restart_young(self, track) -> None:
        """A track not yet confirmed starts again at its next measurement: its rows so far dropped
        (young_restart, young_max_gap_s)."""
        self.rows.drop(track.young_rows)
        if self.smoother is not None:
            self.smoother.hist.pop(track.id, None)
        if self.landmarks is not None:
            self.landmarks.drop(track.id)
        track.filter, track.hits, track.young_rows = None, 0, []
        self.restarted += 1

    def _body(
        self,
        track,
        mask: np.ndarray,
        depth: np.ndarray,
        c: np.ndarray,
        vel: np.ndarray | None,
        static: bool = False,
        oracle_R_cam_obj: np.ndarray | None = None,
        planar: bool = False,
    ):
        """The centre of the track's class body fitted to its mask (bodies.py), or None (no
        template, too small a mask, or a fit that wandered off). The heading: a moving target's
        velocity (vehicles and aircraft alike head where they go; a target that stops keeps it);
        for one never seen moving, ``body_yaws`` headings screened over its first frames
        (bodies.HeadingSearch), then the best of them, searched again alongside once the mask has
        grown (``research_growth``). ``static``: the target's last moving tests said it stands
        still (a parked tank's turret may then slew). ``oracle_R_cam_obj``: the true orientation
        in the camera of a target the ground truth has parked (priors.OraclePriors): its heading
        is taken from it, in this frame's estimated pose, and never searched."""
        tpl = self.templates.get(track.class_id)
        if tpl is None:
            return None
        search = research = None
        px = int(mask.sum())
        # a mask cut by the image border screens no second heading search: its costs are of part
        # of a body, and one scored on a parked truck's last, cut frames (urban seed 12, 370 -> 84
        # px) turned it 90 deg and moved its whole track 1.4 m (the smoother's one place). The
        # first search screens cut masks while it has seen no others (without them a target cut in
        # every frame had no fit and no row, convoy seed 13, and others theirs only later: misses
        # 674 -> 902 of the 24 sequences' 5,485 observations), and starts again at the first whole
        # one; settled on cut views alone, the heading is searched again from the first whole one
        cut = cut_by_border(mask)
        if oracle_R_cam_obj is not None:
            R = self.X[-1][:3, :3] @ oracle_R_cam_obj
            track.yaw = float(np.arctan2(R[1, 0], R[0, 0]))
            track.heading = track.research = None
        elif vel is not None and np.hypot(vel[0], vel[1]) >= 1.0:
            track.yaw = float(np.arctan2(vel[1], vel[0]))
            track.heading = track.research = None  # it drives: it heads where it goes, and its turret is fixed
        elif track.yaw is None:
            if track.heading is None or (not cut and not track.heading.whole):
                track.heading = HeadingSearch(self.cfg.body_yaws, start=np.radians(self.cfg.heading_phase_deg))
            if track.heading.done:
                track.yaw = track.heading.best
            else:
                search = track.heading
                search.px = max(search.px, px)
                search.whole = search.whole or not cut
        elif track.heading is not None:
            # a settled heading is searched again, alongside, once the mask has grown enough
            growth = self.cfg.research_growth_tank if track.class_id in SLEWING_CLASSES else self.cfg.research_growth
            again = px >= growth * track.heading.px or not track.heading.whole
            if growth > 0 and track.research is None and again and not cut:
                track.research = HeadingSearch(self.cfg.body_yaws, start=track.yaw)  # the heading is one
                track.research.whole = True
            research = None if cut else track.research
            if research is not None:
                research.px = max(research.px, px)
        # start where the track's filter expects the target (smoother than this frame's centroid)
        start = c
        if track.filter is not None and track.hits >= self.cfg.min_hits:
            start = track.filter.predict(self._t_s)[1][:3]
        far = self.cfg.heading_shape_range_m
        shape = (
            far > 0
            and static
            and track.heading is not None
            and track.class_id in fmt.AIRCRAFT_CLASSES
            and np.linalg.norm(start - self.X[-1][:3, 3]) >= far
        )
        fit_view = partial(fit_body, depth_weight=self.cfg.body_depth_weight, planar=planar, shape=shape)
        scenes = {}  # this view's fit grids, shared by its fits below
        fit = fit_view(
            tpl,
            mask,
            depth,
            self.K,
            self.X[-1],
            start,
            (track.yaw,) if search is None else (),
            search=search,
            # parked, never seen moving: a turret slews
            slewing=static and (track.heading is not None or oracle_R_cam_obj is not None),
            research=research,
            scenes=scenes,
        )
        if research is not None and research.coarse == 0:  # the heading itself won: it stays
            track.heading.px, track.research = research.px, None
        elif research is not None and research.done:
            research.front = track.heading.front.copy()  # a tank's gun votes so far
            turn = abs(np.angle(np.exp(1j * (research.best - track.yaw))))
            track.yaw = research.best
            track.flip = []
            track.heading, track.research = research, None
            self.researched += 1
            if self.cfg.rebase_var > 0 and turn > np.radians(REBASE_MIN_TURN_DEG) and fit is not None:
                # this view's centre with the new heading; if that explains the view better than the
                # old heading's fit, the filter forgets the old heading's centres (_objects)
                slewing = static and track.heading is not None
                turned = fit_view(
                    tpl, mask, depth, self.K, self.X[-1], start, (track.yaw,), slewing=slewing, scenes=scenes
                )
                if turned is not None and turned.cost < fit.cost:
                    track.rebased = True
                    fit = turned
        if (
            fit is not None
            and self.cfg.flip_views > 0
            and search is None
            and track.heading is not None
            and track.class_id not in SLEWING_CLASSES
        ):
            alt = fit_view(tpl, mask, depth, self.K, self.X[-1], fit.centre, (track.yaw + np.pi,), scenes=scenes)
            ref = None
            ray = fit.centre - self.X[-1][:3, 3]
            if self.cfg.flip_reflect and alt is not None and np.linalg.norm(ray) >= self.cfg.reflect_min_range_m:
                # the heading mirrored in the plane across this view's ray (reflect_margin)
                mirrored = 2 * np.arctan2(ray[1], ray[0]) + np.pi - track.yaw
                ref = fit_view(tpl, mask, depth, self.K, self.X[-1], fit.centre, (mirrored,), scenes=scenes)
            if alt is not None:
                n = self.cfg.flip_views
                row = (fit.cost, alt.cost, ref.cost if ref is not None else np.inf)
                track.flip = [*track.flip, row][-n:]  # the last n views
                if len(track.flip) == n:
                    main, half, other = np.mean(track.flip, axis=0)
                    turn = half < main - self.cfg.flip_margin
                    reflect = ref is not None and other < main - self.cfg.reflect_margin
                    if main < self.cfg.flip_max_cost and (turn or reflect):
                        if turn and not (reflect and other < half):
                            track.yaw = float((track.yaw + np.pi) % (2 * np.pi))
                            fit = alt
                        else:
                            track.yaw = float(ref.yaw % (2 * np.pi))
                            fit = ref
                            self.reflected += 1
                        track.flip = []
                        self.flips += 1
        if (
            fit is not None
            and self.cfg.tank_front_votes
            and search is None
            and static
            and track.heading is not None
            and track.class_id in SLEWING_CLASSES
        ):
            used = tpl.fanned().coarse(CELL_VOXELS)  # the template fit_body fitted (cached)
            front = slew_direction(used, fit, mask, depth, self.K, self.X[-1])
            if front is not None:
                track.heading.add_front(*front)
                fv = track.heading.front
                ahead = np.array([np.cos(track.yaw), np.sin(track.yaw)])
                if fv @ ahead < -self.cfg.tank_front_cos * np.linalg.norm(fv):  # the gun points behind
                    track.yaw = float((track.yaw + np.pi) % (2 * np.pi))
                    self.flips += 1
                    turned = fit_view(
                        tpl, mask, depth, self.K, self.X[-1], fit.centre, (track.yaw,), slewing=True, scenes=scenes
                    )
                    fit = turned if turned is not None else fit  # this view's centre with the turned hull
        # the centroid of a target cut by the image border is metres off: there the fit is
        # checked against its start (the track's prediction) instead
        if fit is None or np.linalg.norm(fit.centre - (start if cut else c)) > BODY_MAX_SHIFT_M:
            return None
        self.body_fits += 1
        return fit.centre

    def _split_merged(self, k: int, t_s: float, assoc: dict, masks: dict, cls: dict, depth: np.ndarray) -> None:
        """Part a mask that holds the pixels of a second target (a segmenter's merged mask) between
        their tracks. A parked track B (tested static, seen at least SPLIT_MIN_HITS times) that no
        mask matched this frame has its last mask carried on by the flow (``Track.ghost``). Where
        the mask matched to another track A covers ``SPLIT_MIN_SHARE`` of that ghost, is mostly
        not in it, and the stereo depth there is B's (near the range B's filter predicts, nearer
        it than A's) and not the rest's, those pixels go to B and the rest stay A's. Not parted:
        an occluder in front of B (its pixels there are at its own depth); a new track A, or one
        whose filter may be where B's is (SPLIT_MIN_APART_M, or the chi-square gate of the two
        predictions), either of which may be B's own target seen again; a rest at the part's
        depth (one target's mask); a moving B, whose ghost misses what it turns into view. Each
        part's disparity plane is fitted again (the merged mask's lay across two surfaces). The
        ghost of B goes on whole, so the next frame's merged mask is parted by it too."""
        cfg = self.cfg
        matched = {tr.id for tr in assoc.values()}
        cam = self.X[-1][:3, 3]
        sgm = self._sgm_depth if self._sgm_depth is not None else depth
        parts: dict[int, np.ndarray] = {}
        boxes: dict[int, tuple | None] = {}  # the masks' boxes, found once
        for b in list(self.tracker.tracks.values()):
            g = b.ghost
            if b.id in matched or g is None or b.filter is None or b.hits < SPLIT_MIN_HITS:
                continue
            tests = self.moving.get(b.id, [])
            if not tests or any(tests[-3:]):
                continue  # a moving target's ghost misses what it turns into view: parked ones only
            gb = bbox(g)
            n_g = int(np.count_nonzero(g[gb[0] : gb[1], gb[2] : gb[3]])) if gb is not None else 0
            if n_g < cfg.min_target_px:
                continue
            best = None
            for tag, a in assoc.items():
                if tag not in boxes or tag in parts:
                    boxes[tag] = bbox(masks[tag])
                if a.id == b.id or not boxes_overlap(boxes[tag], gb):
                    continue  # the boxes do not overlap: neither do the masks
                y0, y1, x0, x1 = gb
                n = int(np.count_nonzero(masks[tag][y0:y1, x0:x1] & g[y0:y1, x0:x1]))
                if n >= SPLIT_MIN_SHARE * n_g and n >= cfg.min_target_px and (best is None or n > best[1]):
                    best = (tag, n)
            if best is None:
                continue
            tag, n = best
            inter = masks[tag] & g
            rest = masks[tag] & ~inter
            if int(rest.sum()) < max(cfg.min_target_px, n):
                continue  # the mask is mostly B's (a track switch, or A hides B): nothing to part
            z = sgm[inter]
            z = z[z > 0]
            if len(z) < 5:
                continue
            zm = float(np.median(z))
            _, xb, Pb = b.filter.predict(t_s)
            p_b = xb[:3]
            r_b = float(np.linalg.norm(p_b - cam))
            tol = SPLIT_DEPTH_TOL_M + 0.05 * r_b
            if not (r_b - SPLIT_SURFACE_M - tol <= zm <= r_b + tol):
                continue
            zr = sgm[rest]
            zr = zr[zr > 0]
            if len(zr) < 5 or abs(float(np.median(zr)) - zm) < tol:
                continue  # the rest is at the same depth: one target's mask, not two targets'
            a = assoc[tag]
            if a.filter is None:
                continue  # a new track: it may be B's target seen again, not a second one
            _, xa, Pa = a.filter.predict(t_s)
            p_a, y = xa[:3], xa[:3] - p_b
            d2 = float(y @ np.linalg.solve(Pa[:3, :3] + Pb[:3, :3], y))
            if np.linalg.norm(y) < SPLIT_MIN_APART_M or d2 < CHI2_3DOF_999:
                continue  # A's filter may be where B's is: one target with two tracks, not two targets
            if abs(zm - float(np.linalg.norm(p_a - cam))) <= abs(zm - r_b):
                continue  # the depth there is as much A's: an occluder, not a merge
            new = max(max(masks), max(parts, default=0)) + 1
            masks[tag] = rest
            masks[new] = inter
            parts[tag], parts[new] = rest, inter
            cls[new] = b.class_id
            assoc[new] = b
            b.last_mask, b.last_frame = inter, k  # (its ghost stays: Tracker.associate carries it on)
            matched.add(b.id)
            self.split_masks += 1
        if parts and cfg.object_stereo and self._lr is not None:
            fb = self.K[0, 0] * self.meta.baseline_m
            new_depth, done = refine_mask_depth(sgm, *self._lr, parts, fb)
            for tag, m in parts.items():
                depth[m] = new_depth[m]
                if tag in done:
                    self._refined.add(tag)
                else:
                    self._refined.discard(tag)

    def _reidentify(self, k: int, t_s: float, assoc: dict, masks: dict, cls: dict, depth: np.ndarray) -> None:
        """Give the masks that started a track this frame the track of a target lost within
        ``reid_frames`` when its filter predicts them (same class, Mahalanobis gate, Hungarian)."""
        from scipy.optimize import linear_sum_assignment

        new = [tag for tag, tr in assoc.items() if tr.filter is None and not tr.votes]
        if not new:
            return
        taken = {tr.id for tr in assoc.values()}
        cands = [
            tr
            for tr in self.tracker.tracks.values()
            if tr.id not in taken and tr.filter is not None and 0 < k - tr.last_frame <= self.cfg.reid_frames
        ]
        if not cands:
            return
        cam = self.X[-1][:3, 3]
        cost = np.full((len(new), len(cands)), np.inf)
        for a, tag in enumerate(new):
            if int(masks[tag].sum()) < self.cfg.min_target_px:
                continue
            c = centroid(masks[tag], depth, self.K, self.X[-1], cls[tag])
            if c is None:
                continue
            if self.offsets:
                c = corrected_centre(c, cls[tag], self.offsets, None, cam)
            sigma = position_sigma_m(float(np.linalg.norm(c - cam)), self.K[0, 0], self.meta.baseline_m, 0.08)
            for b, tr in enumerate(cands):
                if tr.class_id != cls[tag]:
                    continue
                _, x, P = tr.filter.predict(t_s)
                S = P[:3, :3] + np.eye(3) * sigma**2
                y = c - x[:3]
                d2 = float(y @ np.linalg.solve(S, y))
                if d2 < CHI2_3DOF_999 and np.linalg.norm(y) < REID_MAX_M:
                    cost[a, b] = d2
        if not np.isfinite(cost).any():
            return
        ra, rb = linear_sum_assignment(np.where(np.isfinite(cost), cost, 1e9))
        for a, b in zip(ra, rb, strict=True):
            if not np.isfinite(cost[a, b]):
                continue
            tag, old = new[a], cands[b]
            del self.tracker.tracks[assoc[tag].id]
            old.last_mask, old.last_frame = masks[tag], k
            assoc[tag] = old
            self.reids += 1

    # ------------------------------------------------------------------ output
    def write(self, out: str | Path, result: dict, extra: dict) -> None:
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        if self.smoother is not None:
            for row, x in self.smoother.flush():
                self.rows.f[row] = x
        if self.landmarks is not None:
            for rows, p in self.landmarks.solve():
                self.rows.f[rows, :3] = p
                self.rows.f[rows, 3:] = 0.0
        fmt.write_tum(out / "trajectory.tum", np.array(self.t_ns, np.int64), np.array(self.X))
        rows = []
        for r in self.rows.all():  # class by vote over the whole track
            if self.tracker.tracks[r[2]].hits < self.cfg.min_hits:
                continue  # never confirmed
            r = list(r)
            r[3] = self.tracker.tracks[r[2]].class_id
            rows.append([*r[:4], *(f"{x:.6f}" for x in r[4:10]), r[10]])
        fmt.write_csv(out / "targets.csv", fmt.TARGET_COLUMNS, rows)
        pts = voxel_filter(np.concatenate(self.map_pts), self.cfg.map_voxel_m) if self.map_pts else np.zeros((0, 3))
        write_ply(out / "map.ply", pts)
        timing = {k: float(np.median(v)) for k, v in self.timing.items() if v}
        meta = {
            "config": asdict(self.cfg),
            "stereo": self.stereo.settings(),
            "mode": self.cfg.mode,
            "frames": result["frames"],
            "frames_lost": len(result["lost"]),
            "lost": result["lost"],
            "imu_initialised": self.imu_ready,
            "imu_window_optimisations": self.imu_windows,
            "imu_refused_visual_motions": self.imu_refusals,
            # the last gyro bias estimate (rad/s, body frame; loose mode's or the window's), None without
            "gyro_bias_rad_s": None if self.bias is None else [float(x) for x in np.asarray(self.bias.gyroscope())],
            "target_reidentifications": self.reids,
            "target_masks_split": self.split_masks,
            "target_tracks_restarted": self.restarted,
            "target_tracks_aloft": self.aloft,
            "target_body_fits": self.body_fits,
            "target_measurements_gated": self.gated,
            "target_headings_turned": self.flips,
            "target_headings_mirrored": self.reflected,
            "target_headings_searched_again": self.researched,
            "target_places_forgotten": self.rebased,
            "timing": {"slam_fps": result["fps"], "seconds": result["seconds"], "per_stage_ms": timing},
            **extra,
        }
        (out / "run.json").write_text(fmt.dumps_json(meta))


class RowLog:
    """The per-frame target rows [frame, t_ns, track id, class id, x, y, z, vx, vy, vz, moving] in
    growable numpy buffers (~90 bytes a row instead of a Python list's ~500). A row logged
    ``far`` (beyond ``SlamConfig.max_target_range_m``) keeps its place for the smoother but is not
    reported by ``all`` and ``last``; nor is a dropped one (``drop``)."""

    def __init__(self, capacity: int = 1024):
        self.i = np.zeros((capacity, 6), np.int64)  # frame, t_ns, track, class, moving, far
        self.f = np.zeros((capacity, 6))  # position, velocity
        self.n = 0

    def __len__(self) -> int:
        return self.n

    def append(self, r: list, far: bool = False) -> None:
        if self.n == len(self.i):
            self.i = np.concatenate([self.i, np.zeros_like(self.i)])
            self.f = np.concatenate([self.f, np.zeros_like(self.f)])
        self.i[self.n] = [r[0], r[1], r[2], r[3], r[10], int(far)]
        self.f[self.n] = r[4:10]
        self.n += 1

    def _row(self, j: int) -> list:
        a, b = self.i[j], self.f[j]
        return [int(a[0]), int(a[1]), int(a[2]), int(a[3]), *map(float, b), int(a[4])]

    def all(self):
        return (self._row(j) for j in range(self.n) if not self.i[j, 5])

    def last(self, frame: int) -> list[list]:
        """The reported rows of ``frame`` when it is the last frame logged."""
        j = self.n
        while j > 0 and self.i[j - 1, 0] == frame:
            j -= 1
        return [self._row(m) for m in range(j, self.n) if not self.i[m, 5]]

    def drop(self, rows: list[int]) -> None:
        """Rows never to be reported (a young track's, started again)."""
        self.i[rows, 5] = 1

    def rotate(self, R: np.ndarray) -> None:
        self.f[: self.n, :3] = self.f[: self.n, :3] @ R.T
        self.f[: self.n, 3:] = self.f[: self.n, 3:] @ R.T


def voxel_filter(P: np.ndarray, voxel_m: float) -> np.ndarray:
    """The first point of each occupied voxel (in order of arrival)."""
    if len(P) == 0:
        return P
    _, first = np.unique(np.floor(P / voxel_m).astype(np.int64), axis=0, return_index=True)
    return P[np.sort(first)]


def write_ply(path: Path, pts: np.ndarray) -> None:
    head = (
        f"ply\nformat ascii 1.0\ncomment bfm sparse static map (world frame, metres)\nelement vertex {len(pts)}\n"
        "property float x\nproperty float y\nproperty float z\nend_header\n"
    )
    path.write_text(head + "".join(f"{x:.4f} {y:.4f} {z:.4f}\n" for x, y, z in pts))


def open_priors(seq: fmt.Sequence, priors: str | None) -> PriorsSource | None:
    if priors is None:
        return None
    if priors == "gt":
        return GTPriors(seq)
    if priors.startswith("oracle:"):
        return OraclePriors(seq, priors[len("oracle:") :])
    if priors.startswith("socket:"):
        from perception.protocol import SocketPriors

        return SocketPriors(priors[len("socket:") :])
    return FilePriors(seq, priors)


def run_slam(
    seq_dir: str | Path,
    out: str | Path,
    priors: str | None = "gt",
    cfg: SlamConfig | None = None,
    progress: bool = True,
    overwrite: bool = False,
    feed: str | None = None,
) -> dict:
    cfg = (cfg or SlamConfig()).resolved()
    out = Path(out)
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ValueError(f"{out} already holds a run; pass --overwrite or choose another --out")
    seq = fmt.Sequence(seq_dir)
    if "cam1/rgb" not in seq.modalities:
        raise ValueError(
            f"{seq_dir} has no right images (modalities {list(seq.modalities)}): SLAM needs the stereo pair"
        )
    if cfg.mode == "full" and priors is None:
        raise ValueError("full mode needs priors: --priors gt, a priors name, or socket:HOST:PORT")
    src = open_priors(seq, priors if cfg.mode == "full" else None)
    server = None
    if feed:
        from perception.feed import FeedServer

        try:
            server = FeedServer(feed)
        except OSError as e:  # the feed is an extra: SLAM goes on without it
            print(f"bfm slam: warning: {e}; running without the live feed", file=sys.stderr)
    slam = DynamicSLAM(seq.meta, cfg, server, imu=seq.imu() if cfg.imu != "off" else None)
    try:
        r = slam.run(seq, src, progress)
    finally:
        if src is not None:
            src.close()
        if server is not None:
            server.close()
    slam.write(out, r, {"sequence": str(seq_dir), "priors": priors if cfg.mode == "full" else None})
    return json.loads((out / "run.json").read_text())
