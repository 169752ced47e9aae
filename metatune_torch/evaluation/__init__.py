"""Evaluation on plants that are not the training model (sim-to-sim gap) and on PX4."""
