"""Multi-process SITL orchestration: `sim-bridge fly` and `sim-bridge report`.

It starts emulated vehicles (:mod:`sim_bridge`) and companions (:mod:`companion`) as processes,
follows their logs (:mod:`sitl.progress`), stops them (:mod:`sitl.launcher`) and writes the
report (:mod:`sitl.report`). It is the one package that may import both the companion and the
emulator; neither of them imports it (``tests/test_architecture.py``).
"""
