# Ablation: act_sequential_lowdim.yaml where each action sees only the last 10 observations (the paper's "10-step");
# both ready-pose holds last 15-30 steps, so a 10-step window cannot see which socket is done.
base: act_sequential_lowdim.yaml
model:
  history: window=10
