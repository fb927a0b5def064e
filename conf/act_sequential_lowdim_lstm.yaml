# Comparison: act_sequential_lowdim.yaml with an LSTM over the full history instead of Mamba-2.
base: act_sequential_lowdim.yaml
model:
  backbone:
    kind: lstm
