"""The ROS graph's names (DESIGN.md section 2), defined once for every node and reader."""

TOPIC_IMAGE = "/cosfly/camera/image_raw"
TOPIC_CAMERA_INFO = "/cosfly/camera/camera_info"
TOPIC_POSE = "/cosfly/uav/pose"
TOPIC_TRUTH = "/cosfly/target/truth"
TOPIC_PROMPT = "/cosfly/task/prompt"
TOPIC_OUTPUT = "/cosfly/tracker/output"
TOPIC_CMD = "/cosfly/cmd/waypoint"
TOPIC_STATUS = "/cosfly/episode/status"
TOPIC_PATH = "/cosfly/expert/path"
TOPIC_VIZ = "/cosfly/viz/boxes"
TOPIC_CLOCK = "/clock"
SERVICE_RESET = "/cosfly/sim/reset"

# Ours, beyond the contract (DESIGN.md section 10).
TOPIC_EXPERT_CHUNK = "/cosfly/sim/expert_chunk"
TOPIC_RENDER_POSE = "/cosfly/sim/render_pose"
TOPIC_EVAL = "/cosfly/eval/episode"
