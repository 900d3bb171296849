"""The pure core: vehicle model, camera geometry, task rules, policy and learner.

Nothing here touches files, sockets or clocks; the trainer, the emulator and the onboard
agent all call these functions.
"""
