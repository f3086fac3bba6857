"""What the operators share: the tooltip of a greyed-out button, and the render operators' poll."""


def poll_message(cls, message) -> None:
    """Say why ``cls.poll`` refused; Blender 3.0+ shows it in the greyed-out button's tooltip."""
    if hasattr(cls, "poll_message_set"):
        cls.poll_message_set(message)


def poll_idle(cls, context) -> bool:
    """The render operators' poll: one Custom Sampling render at a time, and a scene to render."""
    from ..status import STATUS
    if STATUS.running:
        poll_message(cls, "A Custom Sampling render is already running")
        return False
    return context.scene is not None


def fail(op, exc, detail: str = "") -> set:
    """A render operator's failure: the panel status says it, the operator reports it as an
    error, and the operator ends CANCELLED (its return value)."""
    from ..status import STATUS
    STATUS.reset(f"Failed: {exc}")
    op.report({"ERROR"}, f"{exc}{detail}")
    return {"CANCELLED"}
