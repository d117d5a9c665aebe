"""Memory: the MemorySchedule (how often, how many, the first frame pinned) and the MemoryTokens
transform that keeps the memory queue inside an env."""
