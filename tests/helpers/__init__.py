"""Plain helpers shared by the tests (no tests here): a real `sanex serve`, the pairs of a run
computed in this process, reading .rrd recordings back, and how to start Debian's chromium.
conftest.py makes fixtures of the stateful ones; no test module imports another."""
