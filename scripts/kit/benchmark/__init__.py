"""The parts of scripts/benchmark.py: ``plan`` (scenes, patterns, filters, K from the flags),
``scene`` (one scene's renders, timings and scores), ``analysis`` (curves, equal-time ratios,
headline numbers), ``plots``, ``report`` (results.json, summary.md, readme_snippet.md) and
``runner`` (every scene in turn, or --reanalyse)."""
