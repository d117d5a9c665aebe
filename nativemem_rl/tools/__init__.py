"""Tools behind the bench and diag verbs: what the top-level benchmarks share, their report, and the
privileged-state behaviour-cloning diagnostic."""
