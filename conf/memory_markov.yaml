# Ablation: the same as memory.yaml with a Markovian policy (window of 1 observation).
base: memory.yaml
model:
  history: window=1
