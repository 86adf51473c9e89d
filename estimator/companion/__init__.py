"""The roles of the companion loop, one module each, assembled by :mod:`estimator.runtime`.

``options`` (what a companion is told), ``state`` (what every role shares), ``inbox`` (Zenoh
in), ``membership`` (the peers), ``engaging`` (the engagement's shell), ``autopilot``
(telemetry, identity, reboots), ``pacing`` (when a step starts), ``stepping`` (the step's two
phases), ``setpoints`` (u to the autopilot, fence), ``records`` (the record line), ``status``
(status body, clock and loop figures).
"""
