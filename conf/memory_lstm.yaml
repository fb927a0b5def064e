# Comparison: memory.yaml with an LSTM over the full history instead of Mamba-2.
base: memory.yaml
model:
  backbone:
    kind: lstm
