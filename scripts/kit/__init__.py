"""What the scripts in scripts/ share, so that no script imports another one.

``bootstrap`` (the repository root on sys.path), ``cli`` (exit codes), ``native`` (Cycles' own
render, with its own pixel filter), ``metrics`` (error measures), ``seeds`` (Cycles seed
overrides), ``plots`` (matplotlib without a window, PNG reading), ``jobs`` (a subpass job timed
subpass by subpass); ``compare`` and ``benchmark`` hold the parts of scripts/compare.py and
scripts/benchmark.py.  Importing the package imports no bpy.
"""
