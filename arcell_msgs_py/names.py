"""Topic, service and node names, frame ids and QoS profiles: the one place they are spelled."""

from __future__ import annotations

from rclpy.qos import (
    DurabilityPolicy,
    HistoryPolicy,
    QoSProfile,
    ReliabilityPolicy,
)

# --- nodes (module, class, ROS name, params file and console entry share the name) ---
CELL_SIM = "cell_sim"
ANNOTATOR = "annotator"
RECORDER = "recorder"
DETECTOR = "detector"
SEQUENCE_PLANNER = "sequence_planner"
JIG_PLANNER = "jig_planner"
DASHBOARD = "dashboard"
NODES = (CELL_SIM, ANNOTATOR, RECORDER, DETECTOR, SEQUENCE_PLANNER, JIG_PLANNER, DASHBOARD)

# --- frames ---
FRAME_WORLD = "world"
FRAME_PRODUCT = "product"
FRAME_STAGE = "stage"
FRAME_JIG = "jig"
FRAME_TRAY = "tray"
CAMERAS = ("hand_eye", "overhead")


def camera_frame(camera: str) -> str:
    """Optical frame id of a camera (z forward, x right, y down)."""
    return f"{camera}_optical"


# --- arms and joints ---
ARMS = ("left", "right")
ARM_DOF = 7


def arm_joint_names(arm: str) -> list[str]:
    """The 7 revolute joint names of one arm, in chain order."""
    return [f"{arm}_panda_joint{i}" for i in range(1, ARM_DOF + 1)]


def finger_joint_names(arm: str) -> list[str]:
    return [f"{arm}_panda_finger_joint1", f"{arm}_panda_finger_joint2"]


STAGE_JOINT = "stage_yaw"


def hand_frame(arm: str) -> str:
    """The panda_hand link of one arm: the wrist wrench's frame."""
    return f"{arm}_panda_hand"

# --- cell simulator topics ---
CLOCK = "/clock"
JOINT_STATES = "/cell/joint_states"
PART_IDS = "/cell/part_ids"  # std_msgs/String, schema arcell.part_ids/1, latched
STAGE_COMMAND = "/cell/stage/command"  # std_msgs/Float64, yaw in rad
JIG_STATE = "/cell/jig/state"  # diagnostic_msgs/DiagnosticArray
GT_PART_POSES = "/cell/ground_truth/part_poses"  # geometry_msgs/PoseArray, order given by PART_IDS; scoring only
# (there is no /cell/part_poses: part poses a controller may use come from perception)
CELL_STEPS = "/cell/steps"  # std_msgs/String, schema arcell.cell_steps/1, latched: the running scenario's steps
SIM_DIAGNOSTICS = "/diagnostics"


def arm_trajectory_topic(arm: str) -> str:
    """trajectory_msgs/JointTrajectory commands for one arm."""
    return f"/cell/{arm}_arm/joint_trajectory"


def wrench_topic(arm: str) -> str:
    """geometry_msgs/WrenchStamped: the wrench the surroundings apply to one hand (hand_frame, hand weight
    compensated; sim.cell.Cell.wrench)."""
    return f"/cell/{arm}/wrench"


def image_topic(camera: str) -> str:
    return f"/cell/{camera}/image_raw"


def view_topic(camera: str) -> str:
    """The camera's viewer stream (sensor_msgs/CompressedImage, JPEG scaled down; cell_sim's
    view_rate_hz keeps it at a wall-clock floor while watched): for dashboards, not for perception."""
    return f"/cell/{camera}/view/compressed"


def camera_info_topic(camera: str) -> str:
    return f"/cell/{camera}/camera_info"


def gt_mask_topic(camera: str) -> str:
    """Per-pixel body-id mask (32SC1) rendered with the image."""
    return f"/cell/ground_truth/{camera}/mask"


# --- cell simulator services ---
def gripper_service(arm: str) -> str:
    """std_srvs/SetBool: true closes the gripper."""
    return f"/cell/{arm}_gripper/close"


JIG_VACUUM = "/cell/jig/vacuum"  # std_srvs/SetBool: true evacuates (holds)
# diagnostic_msgs/AddDiagnostics is the standard "string in, success+message out"
# service; the string carries a schema-validated JSON request (arcell.spawn_part/1).
SPAWN_PART = "/cell/spawn_part"
REMOVE_PART = "/cell/remove_part"
RESET_CELL = "/cell/reset"  # std_srvs/Trigger
CELL_COMMAND = "/cell/command"  # AddDiagnostics, arcell.cell_command/1: queries, IK paths, assembly primitives

# --- perception / recording / learning ---
ANNOTATIONS = "/perception/annotations"  # std_msgs/String, schema arcell.detections/1
MASKED_IMAGE = "/perception/masked_image"  # sensor_msgs/Image
ANNOTATOR_CAMERA_POSE = "/annotator/camera_in_table"  # geometry_msgs/PoseStamped: camera optical frame in the table frame
ANNOTATOR_BACKGROUND = "/annotator/background"  # sensor_msgs/Image, latched: empty scene for the pedestal mask
DETECTIONS = "/perception/detections"  # std_msgs/String, schema arcell.detections/1
DETECTION_MARKERS = "/perception/detection_markers"  # visualization_msgs/MarkerArray
COLLECTION_PROGRESS = "/recording/progress"  # diagnostic_msgs/DiagnosticArray
# the whole-cell run's own collection sessions (the surprise part on the rotating stage, in the scenario's
# process): its camera frames and the marker annotator's labels, for the run's bag
COLLECTION_IMAGE = "/collection/image_raw"  # sensor_msgs/Image, rgb8
COLLECTION_CAMERA_INFO = "/collection/camera_info"  # sensor_msgs/CameraInfo
COLLECTION_ANNOTATIONS = "/collection/annotations"  # std_msgs/String, schema arcell.detections/1
COLLECTION_FRAME = "collection_camera"  # frame_id of the collection's camera

# --- planning ---
ASSEMBLY_PLAN = "/planning/assembly_plan"  # std_msgs/String, schema arcell.assembly_plan/1, latched
PLAN_MARKERS = "/planning/plan_markers"  # visualization_msgs/MarkerArray, latched
FIXING_PLAN = "/planning/fixing_plan"  # std_msgs/String, schema arcell.fixing_plan/1, latched


def private_service(node: str, name: str) -> str:
    """Fully qualified ~/name of a node in the root namespace."""
    return f"/{node}/{name}"


# --- QoS ---
QOS_SENSOR = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""Images, camera info, joint states: reliable so recorders lose nothing, depth 10."""

QOS_STATE = QOS_SENSOR

QOS_COMMAND = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=10,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)

QOS_LATCHED = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.TRANSIENT_LOCAL,
)
"""Plans and part lists: a late joiner gets the last message."""

QOS_RECORD = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=200,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""What the recorder subscribes with: a deep queue so bursts are not dropped."""

QOS_SERVICE = QoSProfile(
    history=HistoryPolicy.KEEP_LAST,
    depth=1000,
    reliability=ReliabilityPolicy.RELIABLE,
    durability=DurabilityPolicy.VOLATILE,
)
"""Services and their clients: requests (and replies) queue 1000 deep, so a burst of a few hundred async
calls is answered in full (rclpy's default keeps 10 and drops the rest unanswered). A client that bursts
must create its client with this profile too: its reply queue is as deep as it says."""
