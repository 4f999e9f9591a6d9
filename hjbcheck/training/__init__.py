"""Training: the loop, the replay buffer, curves and the run file."""
