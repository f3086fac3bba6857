"""Pure-NumPy core of Custom Sampling.

Nothing in this package imports ``bpy``: patterns, their analysis, filters, reconstruction and
EXR I/O are tested in plain Python and shared by the add-on, the scripts and the tests.
"""
