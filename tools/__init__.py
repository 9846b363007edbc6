"""Tools for developers: comparisons of this tree with another commit's (not tests, not benchmarks)."""
