# Comparison: memory.yaml with a causal Transformer over the full history instead of Mamba-2.
base: memory.yaml
model:
  backbone:
    kind: transformer
    n_heads: 4
