"""Evaluation: how good a motion is, and the ``intercmdm eval ...`` / ``data-check`` commands.

- ``metrics``: the metric math (MPJPE, Pos Disc, B/NB, skating, FID, R-precision, ...; numpy);
- ``evaluator``: InterGen's InterCLIP evaluator rebuilt in PyTorch, for ``eval t2m``;
- ``physics``: the physical plausibility statistics of ``eval physics`` (numpy only);
- ``captions``: does the motion do what its caption says, for ``eval captions`` (numpy only);
- ``commands``: the ``intercmdm eval recon | long-horizon | t2m | physics | captions`` and
  ``intercmdm data-check`` commands (they produce the motions and feed the modules above).
"""
