"""How latents are made: the flow-matching objective, the sampler and the streaming rollout (torch).

- ``flow``: the block-wise flow-matching training objective with multi-task mask sampling (training);
- ``sampler``: one caption segment of blocks, denoised with the pyramid schedule, CFG and the
  uncached ``Denoiser``;
- ``engine``: ``StreamEngine``, the cached streaming denoiser (KV cache per final block; fp32, bf16,
  fp16, int8 weights; docs/ENGINE.md);
- ``rollout``: the latent rollout over a caption timeline, segment after segment, with a
  ``RolloutState`` to stop and extend later.
"""
