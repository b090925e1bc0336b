# Published at episode start, after every decision step, at the end
uint8 RUNNING=0
uint8 DONE=1             # planned length reached
uint8 COLLISION=2
uint8 ABORTED=3          # reset, shutdown or a fault before the planned end
std_msgs/Header header
string episode_id
string suite             # e.g. seen-test, unseen-test, train
string map_family
uint32 map_seed
string difficulty        # Easy, Medium or Hard (graded on the expert rollout), or empty
float32 occ_rate         # the expert rollout's occ_rate used for that grade
uint32 planned_frames    # episode length in frames
uint32 frame             # frames executed so far
uint32 step              # decision steps executed so far
uint8 state
