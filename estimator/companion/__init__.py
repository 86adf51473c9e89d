"""The roles of the companion loop, assembled by :mod:`estimator.runtime`.

``options`` (what a companion is told) and ``state`` (what every role shares).
"""
