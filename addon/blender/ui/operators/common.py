"""What the operators share: the tooltip of a greyed-out button."""


def poll_message(cls, message) -> None:
    """Say why ``cls.poll`` refused; Blender 3.0+ shows it in the greyed-out button's tooltip."""
    if hasattr(cls, "poll_message_set"):
        cls.poll_message_set(message)
