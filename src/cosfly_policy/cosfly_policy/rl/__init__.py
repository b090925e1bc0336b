"""Closed-loop reinforcement fine-tuning of CosFly-VLA's action expert (EG-FPO, paper 4.3).

egfpo.py (the objective, pure torch), actor.py (frozen observer + trainable flow mean),
rollout.py (trajectories in the simulator), workers.py (in-process or Ray), trainer.py (the
loop, logs, plots, checkpoints), config.py and cli.py (``cosfly-train rl``), toy.py (a
simulator-free problem for tests and benchmarks).
"""
