"""Learned models: ConcentrationNet, the AllTracker architecture, TETO, checkpoints.

- :mod:`teto_ros.models.concentration`: ``ConcentrationNet`` (B-bin stack -> 3 channels).
- :mod:`teto_ros.models.alltracker`: ``AllTracker`` (official checkpoint key layout).
- :mod:`teto_ros.models.alltracker_blocks`: its building blocks.
- :mod:`teto_ros.models.teto`: ``TETO`` / ``TETOConfig`` (ConcentrationNet -> AllTracker).
- :mod:`teto_ros.models.checkpoint`: TETO checkpoint format, official AllTracker loading.
- :mod:`teto_ros.models.inference`: ``StreamingTracker``, ``track_queries``, devices.

See docs/model.md. Submodules are imported on demand (this package imports no torch).
"""
