"""pi2-dist: Policy Improvement with Path Integrals as a distributed rollout service."""

__version__ = "0.1.0"
