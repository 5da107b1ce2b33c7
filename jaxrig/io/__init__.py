"""Readers and writers: rig scenes on disk, trajectories, synthetic scenes."""
