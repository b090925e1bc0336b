# One policy decision
std_msgs/Header header   # stamp: time of the newest input frame
uint32 step              # decision index in the episode, from 0
float32[4] bbox          # predicted current box, 0-1000 grid
float32 visibility       # predicted probability that the target is visible
uint8 horizon            # chunk length H_a (8)
float32[] action_chunk   # H_a x 4, row-major (dx dy dz dyaw), m and rad, before the clamp
float32[4] executed      # the first delta after the feasibility clamp
string policy            # policy id, e.g. cosfly-vla, expert, servo
float32 latency_ms       # inference wall time of this decision
