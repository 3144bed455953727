"""svvla: Speculative Verification for VLA control across machines (planner service + edge verifier)."""

__version__ = "0.1.0"
