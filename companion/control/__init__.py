"""The flown command path (pure numpy) and its flight-model simulator.

:mod:`companion.control.command`: what the companion sends each step (normalised law,
filtered damping, integral action, common-mode anchor, priority saturation).
:mod:`companion.control.flightsim`: the same loop vectorised over runs, with the vehicle
response and estimate-error models of :mod:`flightmodel`.
"""
