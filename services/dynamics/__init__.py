"""Learned FOB dynamics: data collection in the simulator, the TCN + residual model, training
and evaluation against baselines (``bris dynamics collect|train|eval``)."""
