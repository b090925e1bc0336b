# One decision step of motion, world frame (map, ENU)
std_msgs/Header header   # stamp: decision time; frame_id: map
float64 dx               # m
float64 dy               # m
float64 dz               # m
float64 dyaw             # rad, counter-clockwise
