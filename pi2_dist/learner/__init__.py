"""Learner side: the optimizer loop, in-process or over Zenoh."""
