"""Digital Clay as the haptic interface of a remote manipulator (``docs/teleoperation.md``).

The remote site is a MuJoCo scene (:mod:`.scene`): an end effector of avatar pins, one per
local pin, on a carriage the operator moves. :mod:`.coupling` couples each local pin to its
avatar pin over a link; :mod:`.remote` runs the remote site as a Zenoh node and :mod:`.bench`
measures the coupling.
"""
