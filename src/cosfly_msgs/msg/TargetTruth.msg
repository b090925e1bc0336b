# Simulator truth for one camera frame
std_msgs/Header header   # stamp: the camera frame's time
uint32 frame             # frame index in the episode, from 0
bool visible             # in_view and vis_frac >= 0.6 and 2 < distance < 50
bool in_view             # projected target box intersects the image
float32 vis_frac         # unblocked line-of-sight rays / 5
float32 distance         # m, camera to target centre
float32[4] bbox          # x1 y1 x2 y2 on the 0-1000 grid, clipped to the image; zeros if not in view
geometry_msgs/Pose pose  # target pose in map
