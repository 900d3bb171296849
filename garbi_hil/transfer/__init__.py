"""The sim-to-real transfer test (``garbi-transfer``).

One policy, one seeded set of target positions, three settings: (a) the fast simulator
(core model, no images), (b) the HIL link against the emulator in lockstep with rendering
and vision, (c) the same link with the emulator's mismatch presets. ``targets`` makes the
target set, ``fast`` and ``hil`` run the settings, ``stats`` turns episodes into rates,
means, intervals, gaps and the CI gate, and ``report`` prints and saves them.
"""
