# Ablation: act_sequential_lowdim.yaml with a Markovian policy (a window of 1 observation).
base: act_sequential_lowdim.yaml
model:
  history: window=1
