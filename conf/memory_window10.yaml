# Ablation: the same as memory.yaml, but each action sees only the last 10 observations (the paper's "10-step").
base: memory.yaml
model:
  history: window=10
