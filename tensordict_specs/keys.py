"""Every tensordict key of the framework, in one place.

No other module spells a key as a literal: import the constant instead, so that a renamed key is
one edit and ``grep`` finds every reader and writer. Nested keys are tuples, as tensordict expects.

Per frame (unbatched) shapes are given in brackets; streams add leading batch dims ``[B, T]``.
Frames: the ego frame has its origin at the rear axle, x forward, y left, z up (nuPlan/NAVSIM);
cameras use the OpenCV convention (x right, y down, z forward). Units: metres, seconds, radians.
"""

from __future__ import annotations

# --- observation -------------------------------------------------------------------------------
OBS = "obs"
OBS_IMAGES = (OBS, "images")  # uint8 [N_cam, 3, H, W]
OBS_INTRINSICS = (OBS, "intrinsics")  # float32 [N_cam, 3, 3]
OBS_CAM2EGO = (OBS, "cam2ego")  # float32 [N_cam, 4, 4], OpenCV camera frame -> ego frame
OBS_EGO = (OBS, "ego")
OBS_EGO_SPEED = (OBS, "ego", "speed")  # float32 [1], m/s along x
OBS_EGO_VELOCITY = (OBS, "ego", "velocity")  # float32 [2], ego frame, m/s
OBS_EGO_ACCELERATION = (OBS, "ego", "acceleration")  # float32 [2], ego frame, m/s^2
OBS_EGO_YAW_RATE = (OBS, "ego", "yaw_rate")  # float32 [1], rad/s
OBS_COMMAND = (OBS, "command")  # bool one-hot [6], CARLA road options
OBS_NAVSIM_COMMAND = (OBS, "navsim_command")  # bool one-hot [4], NAVSIM driving command
OBS_EGO2WORLD = (OBS, "ego2world")  # float32 [4, 4]
OBS_ROUTE = (OBS, "route")  # float32 [N_r, 2], the route ahead, ego frame, ROUTE_SPACING apart
ROUTE_POINTS = 30  # N_r of obs.route (closed loop; bevad.data.route_inputs on the sample path)
ROUTE_SPACING = 2.0  # metres of route between obs.route points, the first one ROUTE_SPACING ahead
IS_INIT = "is_init"  # bool [1], True at the first frame of a stream

# --- bookkeeping -------------------------------------------------------------------------------
EPISODE = "episode"  # int64 [], episode index in a dataset
FRAME = "frame"  # int64 [], frame index within its episode
TIMESTAMP = "timestamp"  # int64 [], nanoseconds

# --- targets (from the logged future) ----------------------------------------------------------
TARGET = "target"
TARGET_TRAJECTORY = (TARGET, "trajectory")  # float32 [N_t, 3] (x, y, heading), 0.2 s apart
TARGET_TRAJECTORY_VALID = (TARGET, "trajectory_valid")  # bool [N_t]
TARGET_PATH = (TARGET, "path")  # float32 [N_p, 2], 1 m apart along the driven path
TARGET_PATH_VALID = (TARGET, "path_valid")  # bool [N_p]
TARGET_SPEED = (TARGET, "speed")  # float32 [N_t], m/s at each trajectory step
TARGET_DISTANCE = (TARGET, "distance")  # float32 [N_t], travelled distance at each step, m
TARGET_NAVSIM_TRAJECTORY = (TARGET, "navsim_trajectory")  # float32 [8, 3], 0.5 s apart
TARGET_NAVSIM_TRAJECTORY_VALID = (TARGET, "navsim_trajectory_valid")  # bool [8]
TARGET_BOXES = (TARGET, "boxes")  # float32 [M, 7] (x, y, z, length, width, height, yaw), ego frame
TARGET_BOX_VELOCITY = (TARGET, "box_velocity")  # float32 [M, 2], ego frame
TARGET_LABELS = (TARGET, "labels")  # int64 [M], index into DETECTION_CLASSES
TARGET_BOX_MASK = (TARGET, "box_mask")  # bool [M], True for real (not padded) boxes
# bool [2, H_bev*s, W_bev*s]: drivable area and lane centrelines in the (augmented) BEV frame,
# added on the sample path by bevad.data.map_targets.MapTargets (not stored in datasets)
TARGET_MAP = (TARGET, "map")

# --- augmentation ------------------------------------------------------------------------------
AUG = "aug"
AUG_BEV_FROM_EGO = (AUG, "bev_from_ego")  # float32 [4, 4], BEV camera augmentation applied

# --- model outputs -----------------------------------------------------------------------------
IMAGE_FEATURES = ("image", "features")  # float32 [N_cam, C, h, w]
BEV_FEATURES = ("bev", "features")  # float32 [C, H_bev, W_bev]
BEV_PREV_FEATURES = ("bev", "prev_features")  # float32 [C, H_bev, W_bev], aligned memory
BEV_PREV_VALID = ("bev", "prev_valid")  # bool [1], True where prev_features holds real history
BEV_VISIBLE = ("bev", "visible")  # bool [H_bev, W_bev], seen by at least one camera
SCENE_TOKENS = ("scene", "tokens")  # float32 [N_tok, D]
SCENE_MASK = ("scene", "mask")  # bool [N_tok], True = padded (dropped) token
SCENE_POSITIONS = ("scene", "positions")  # float32 [N_tok, D] sinusoidal position embedding
PLAN = "plan"
PLAN_PATH = (PLAN, "path")  # float32 [N_p, 2]
PLAN_SPEED = (PLAN, "speed")  # float32 [N_t]
PLAN_DISTANCE = (PLAN, "distance")  # float32 [N_t]
PLAN_TRAJECTORY = (PLAN, "trajectory")  # float32 [N_t, 3] (x, y, heading)
PLAN_TRAJECTORY_VALID = (PLAN, "trajectory_valid")  # bool [N_t]
PLAN_NAVSIM_TRAJECTORY = (PLAN, "navsim_trajectory")  # float32 [8, 3]
PLAN_NORMALIZED = (PLAN, "normalized")  # sub-tensordict: the planner's normalised groups
# one entry per plan representation group, float32 [N_g, c_g] in the representation's units
PLAN_NORMALIZED_PATH = (*PLAN_NORMALIZED, "path")  # disentangled: [N_p, 2]
PLAN_NORMALIZED_DISTANCE = (*PLAN_NORMALIZED, "distance")  # disentangled: [N_t, 1]
PLAN_NORMALIZED_TRAJECTORY = (*PLAN_NORMALIZED, "trajectory")  # entangled: [N_t, 4]
PLAN_NORMALIZED_NAVSIM_TRAJECTORY = (*PLAN_NORMALIZED, "navsim_trajectory")  # navsim: [8, 4]
PLAN_AUX_PATH = (PLAN, "aux_path")  # float32 [N_p, 2], deformable layer's intermediate path, m
DET = "det"
DET_LOGITS = (DET, "logits")  # float32 [Q, N_cls]
DET_BOXES = (DET, "boxes")  # float32 [Q, 7]
DET_BOX_VELOCITY = (DET, "box_velocity")  # float32 [Q, 2]
DET_LAYER_LOGITS = (DET, "layer_logits")  # float32 [L, Q, N_cls], every decoder layer
DET_LAYER_CODES = (DET, "layer_codes")  # float32 [L, Q, 10], box codes of every decoder layer
MAP_LOGITS = ("map", "logits")  # float32 [2, H_bev*s, W_bev*s], the map head's per-pixel logits

# --- action ------------------------------------------------------------------------------------
ACTION = "action"
ACTION_STEER = (ACTION, "steer")  # float32 [1] in [-1, 1], positive steers left
ACTION_THROTTLE = (ACTION, "throttle")  # float32 [1] in [0, 1]
ACTION_BRAKE = (ACTION, "brake")  # float32 [1] in [0, 1]

# --- vocabularies ------------------------------------------------------------------------------
#: CARLA RoadOption order (index = one-hot position); CARLA's VOID (-1) is not a valid command.
CARLA_COMMANDS = (
    "left",
    "right",
    "straight",
    "lane_follow",
    "change_lane_left",
    "change_lane_right",
)
#: NAVSIM driving command order (``pdms.md`` 4.1): one-hot over these four.
NAVSIM_COMMANDS = ("left", "straight", "right", "unknown")
#: Detection classes of the reference implementation (bevad-reference.md, detection head).
DETECTION_CLASSES = (
    "vehicle",
    "bike",
    "person",
    "static_object",
    "traffic_light.red",
    "traffic_light.green",
    "traffic_sign.stop",
)


def key_name(key: str | tuple[str, ...]) -> str:
    """A key as users write it in messages and configs: ``("plan", "path")`` -> ``"plan.path"``."""
    return key if isinstance(key, str) else ".".join(key)


def parse_key(name: str | tuple[str, ...]) -> str | tuple[str, ...]:
    """Inverse of :func:`key_name`: ``"plan.path"`` -> ``("plan", "path")``."""
    if isinstance(name, tuple):
        return name
    parts = tuple(name.split("."))
    return parts[0] if len(parts) == 1 else parts
