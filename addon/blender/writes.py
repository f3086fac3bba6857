"""Scene writes that Blender's read-only state cannot refuse.

Blender refuses Python writes to ID data (scenes, images, objects) while a callback it marks
read-only runs: a panel's ``draw``, or Cycles' Python render callback on the render thread.  The
mark is one global flag for every thread, saved and restored around each such callback, so the
render thread and the UI drawing at the same moment can leave it set after both have finished.
Seen in Blender 3.4 on a loaded machine: after a cancelled render every write from a timer or a
modal operator was refused ("Writing to ID classes in this context is not allowed") for over
60 s, and disabling the add-on failed half-way ("can't set in readonly state").

The same flag refuses operator calls from Python ("can't modify blend data in this state
(drawing/rendering)"), the modal render's ``render.render`` among them.

A property update callback is where Blender lifts the flag for Python (``bpy_props``: writes are
switched on for the callback when they were off, and the flag is put back after it), and
window-manager properties are exempt from the check, so setting one always reaches its callback.
``call(fn, ...)`` runs ``fn`` inside the update callback of a hidden window-manager property.
"""
import bpy

GATE = "custom_sampling_write_gate"
_PENDING = []  # (fn, args, result box) waiting for the gate's update callback
_INSIDE = [False]


def _run(_self, _context):
    _INSIDE[0] = True
    try:
        while _PENDING:
            fn, args, kwargs, box = _PENDING.pop(0)
            try:
                box.append((True, fn(*args, **kwargs)))
            except BaseException as exc:  # noqa: BLE001 - re-raised by call() in the caller
                box.append((False, exc))
    finally:
        _INSIDE[0] = False


def call(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` with Blender's Python writes allowed; its result, or its exception."""
    wm = bpy.context.window_manager
    if _INSIDE[0] or wm is None or not hasattr(bpy.types.WindowManager, GATE):
        return fn(*args, **kwargs)
    box = []
    item = (fn, args, kwargs, box)
    _PENDING.append(item)
    setattr(wm, GATE, (getattr(wm, GATE) + 1) % 1024)
    if not box:  # the update did not run (should not happen): run it here rather than lose it
        _PENDING.remove(item)
        return fn(*args, **kwargs)
    ok, value = box[0]
    if not ok:
        raise value
    return value


_HOLDS = [0, False]  # [restores still to run through the gate, unregister waiting for them]


def hold() -> None:
    """Keep the gate registered past ``unregister`` until ``release``: the scene restore that
    waits for Cycles' job to end runs after the add-on is disabled, and needs the gate then."""
    _HOLDS[0] += 1


def release() -> None:
    _HOLDS[0] -= 1
    if _HOLDS[0] <= 0 and _HOLDS[1]:
        _HOLDS[:] = [0, False]
        _remove_gate()


def register() -> None:
    _HOLDS[1] = False
    bpy.types.WindowManager.custom_sampling_write_gate = bpy.props.IntProperty(
        options={"HIDDEN", "SKIP_SAVE"}, update=_run,
        description="Internal: setting it runs Custom Sampling's queued scene writes")


def unregister() -> None:
    if _HOLDS[0] > 0:
        _HOLDS[1] = True  # release() removes the gate once the last held restore has run
        return
    _remove_gate()


def _remove_gate() -> None:
    if not hasattr(bpy.types.WindowManager, GATE):
        return
    try:
        del bpy.types.WindowManager.custom_sampling_write_gate
    except AttributeError as exc:  # Blender's stuck read-only state: the gate itself cannot go
        print(f"Custom Sampling: left its hidden window-manager property registered ({exc})")
