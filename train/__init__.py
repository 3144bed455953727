"""Training of svvla's models from recorded demonstrations (planner now; verifier next)."""
