"""`svvla eval`: suites x methods x seeds through the real planner server and edge runtime, with tables."""
