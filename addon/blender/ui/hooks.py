"""Named hooks through which property update callbacks ask for work they must not do themselves.

A property update callback runs inside Blender's RNA update, for every change, and belongs to the
declarations (``properties``), which must not import the operators that do the work.  So the
callback only announces the change here, and whoever does the work connects to it at register()
time (live re-filter: ``live_refilter.register``).  Nothing connected, nothing happens: the
properties work the same with or without the rest of the add-on registered.
"""
_RECONSTRUCTION_CHANGED = []  # callables taking the changed Scene.custom_sampling


def connect_reconstruction_changed(fn) -> None:
    """Call ``fn(settings)`` whenever a reconstruction setting (filter, radius, ...) changes."""
    if fn not in _RECONSTRUCTION_CHANGED:
        _RECONSTRUCTION_CHANGED.append(fn)


def disconnect_reconstruction_changed(fn) -> None:
    while fn in _RECONSTRUCTION_CHANGED:
        _RECONSTRUCTION_CHANGED.remove(fn)


def reconstruction_changed(settings) -> None:
    """Announce that a reconstruction setting of ``settings`` (Scene.custom_sampling) changed."""
    for fn in tuple(_RECONSTRUCTION_CHANGED):
        fn(settings)
