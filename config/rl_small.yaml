# EG-FPO from the shipped SFT checkpoint, sized for a 2-core machine (~5 min):
# 4 iterations x 2 start conditions x (3 online + 1 expert anchor) trajectories of 60 frames,
# rollouts on 2 local Ray workers. `cosfly-train rl --config config/rl_small.yaml`.
init_checkpoint: ""        # the shipped default (src/cosfly_policy/.../checkpoints/default)
suite: rl
split: rl-train
planned_frames: 60
iterations: 4
groups_per_iteration: 2
k: 3
sigma: 0.1
lr: 1.0e-4
epochs: 2
minibatch: 64
seed: 0
ray: local
workers: 2
ray_num_cpus: 2
