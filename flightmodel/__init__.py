"""Vehicle models shared by the emulator and the companion's flight-model simulator.

Pure numpy (no I/O, no clock): how an autopilot realises an acceleration setpoint
(:mod:`flightmodel.response`) and what its state estimate gives a companion
(:mod:`flightmodel.estimate`). ``sim_bridge`` (the MAVLink emulator) and ``companion``
(``companion simulate --model flight``) both import this package; neither imports the other.
"""
