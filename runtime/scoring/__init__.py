"""Scoring a drive: the paper's reward and the personalities' (``reward``), the metrics of a set of
trajectories (``metrics``) and the quality bars a model is held to (``quality``)."""
