"""The parts of scripts/compare.py: ``options`` (what the flags ask for), ``render`` (custom,
per-pixel and native renders, cached), ``measure`` (the methods and their errors),
``comparison`` (the passes, in order), ``plots`` (contact sheets, pattern panels) and
``report`` (results.json and results.md); for scripts/equal_time.py, ``equal_time`` (samples that
fit a time, the equal-time run, noise removal, the verdict) and ``equal_time_run`` (its run)."""
