"""The evaluation of runs (thesis chapter 5), pure: arrays in, pydantic models out; nothing here
reads a database, serves HTTP or records.

``data`` (a run's arrays and the checkpoint checks), ``encoders`` (the encoders fitted for an
evaluation), ``metrics`` (the metric functions on arrays), ``statistics`` (over seeds), ``models``
(the report and the per-run metrics), ``report`` (computing them).
"""
