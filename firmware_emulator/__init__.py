"""GARBI vehicle emulator: the AUV as MAVLink 2 firmware, with its camera on Zenoh.

The physics, camera geometry and task rules come from ``garbi_hil.core``; this package
adds the clock, the rendering and the two links. Run it as ``garbi-emulator`` or
``python -m firmware_emulator``.
"""
