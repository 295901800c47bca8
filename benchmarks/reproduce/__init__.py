"""Reproduce the paper's comparison: {SAC, PPO} x {GPP, BPP-exact, BPP-paper-MLP} x seeds.

Tasks: Wahba (``bpp/Wahba-v0``), ReachPose-v1 and PickCube-v1 with the pose
heads. :mod:`~benchmarks.reproduce.grid` defines the cells and their ``bpp``
commands, :mod:`~benchmarks.reproduce.runner` runs them (resuming across
sessions), :mod:`~benchmarks.reproduce.report` writes the plots and the
table. Command line: ``python -m benchmarks.reproduce --help``.
"""
