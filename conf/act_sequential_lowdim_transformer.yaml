# Comparison: act_sequential_lowdim.yaml with a causal Transformer over the full history instead of Mamba-2.
base: act_sequential_lowdim.yaml
model:
  backbone:
    kind: transformer
    n_heads: 4
