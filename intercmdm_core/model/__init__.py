"""The networks of the paper's figure: the causal motion VAE (`vae.py`), the dual-stream causal DiT
(`dit.py`) with its four attention masks (`masks.py`), and the frozen text encoders (`text.py`).

How latents are sampled from them lives in `sampling/` (`sampler.py`, `engine.py`, `rollout.py`), and
`pipeline.py` wires model, sampler and text encoder together.
"""
