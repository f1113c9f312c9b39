"""Learning: sensor-to-cage deformers (GAT, MLP, direct), checkpoints, training, EMA.

Importable without the runtime: depends on torch, torch_geometric, safetensors, numpy,
tqdm and matplotlib only.
"""
