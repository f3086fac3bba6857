"""What a running or finished render tells the user: the STATUS object and its texts.

The panel shows STATUS through read-only getter properties (``properties``: ``progress``,
``progress_text``, ``is_rendering``), so it lives in Python, is never saved in the .blend, and is
set by whichever path rendered (the modal driver, the blocking render, re-filter).  The progress
and error texts are here too so that every path words them the same way (the summary of a
finished render is ``result_image.summary``, beside the images it names).
"""
from ...core import capabilities


class RenderStatus:
    """What the modal render reports; the panel shows it through the getter properties."""

    def __init__(self):
        self.reset()

    def reset(self, text=""):
        self.running = False
        self.fraction = 0.0
        self.text = text

    def __repr__(self):
        return f"RenderStatus(running={self.running}, fraction={self.fraction:.3f}, text={self.text!r})"


STATUS = RenderStatus()


def redraw(context=None) -> None:
    """Redraw the editors that show STATUS or the result (Properties, Image Editors)."""
    import bpy

    wm = context.window_manager if context is not None else bpy.context.window_manager
    for win in wm.windows:
        for area in win.screen.areas:
            if area.type in {"PROPERTIES", "IMAGE_EDITOR"}:
                area.tag_redraw()


def error_text(exc: Exception) -> str:
    """User errors (ValueError and friends) speak for themselves; anything else is a bug: name it."""
    if isinstance(exc, (ValueError, OSError, RuntimeError)):
        return str(exc)
    return f"internal error {type(exc).__name__}: {exc}"


def format_eta(seconds: float) -> str:
    seconds = max(0, int(round(seconds)))
    if seconds >= 3600:
        return f"{seconds // 3600}:{seconds % 3600 // 60:02d}:{seconds % 60:02d}"
    return f"{seconds // 60}:{seconds % 60:02d}"


def progress_text(p, mode: str = "shift", eta=None) -> str:
    """``eta``: seconds left, when not the frame's own ``p.eta`` (Render Animation: the whole
    animation's)."""
    eta = p.eta if eta is None else eta
    if capabilities.step_unit(mode) == "Render":  # Progress counts Cycles renders of per-pixel slots
        return f"Render {p.subpass} of {p.total} ({mode}), ETA {format_eta(eta)}"
    src = " (cached)" if p.from_cache else ""
    return f"Subpass {p.subpass} of {p.total}{src}, ETA {format_eta(eta)}"


def frame_prefix(frame: int, position: int, count: int) -> str:
    """What Render Animation puts before the frame's own progress text."""
    return f"Frame {frame} ({position} of {count}): "


def task_text(job, task) -> str:
    """What the modal render is doing while ``task``'s Cycles render runs."""
    if task.probe >= 0:
        return "Noise probe: is the scene deterministic?"
    if getattr(job, "mode", "shift") != "shift":
        return f"Render {task.subpass + 1} of {job.renders} ({job.mode}), rendering"
    return f"Subpass {len(job.done)} of {job.settings.subpasses}, rendering"
