# Ablation: act_sequential_lowdim.yaml where each action sees only the last 10 observations (the paper's "10-step");
# both ready-pose holds last 15-30 steps, so a 10-step window cannot see which socket is done.
# Every step runs its own 10-step window from the zero state: 10x the tokens of the full history, about 18x its
# time on a CPU (benchmarks/window_cost.py). On a CPU add `--model.sampled_steps 64`: each batch then trains on
# 64 steps of each ~700-step trajectory, drawn at random, and runs only their windows (window_cost.py's
# `window=10@64`: 1.3x the full history); validation still takes every step.
base: act_sequential_lowdim.yaml
model:
  history: window=10
