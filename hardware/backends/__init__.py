"""Adapter backends (sim-ir, sim-can, socketcan, serial-ir) and the sim-side hosts of their far ends.

Import a backend module directly, or let :func:`protege.hardware.make_adapter` load it by name.
"""
