"""Plain helpers shared by the tests (no tests here): a real `sanex serve`, the pairs of a run
computed in this process, and reading .rrd recordings back. conftest.py makes fixtures of the
stateful ones; no test module imports another."""
