"""What an output path's extension means: the image format the command line writes there.

One table (``FORMATS``), checked before anything renders (``output_format``):

    extension      format                          bits          through
    .exr           OpenEXR, float (multilayer      32 float      nothing: linear scene values,
                   with passes)                                  the add-on's own writer
    .png           PNG, RGBA                       8 or 16       the scene's view transform, look,
    .jpg, .jpeg    JPEG, RGB, quality 90           8             exposure and gamma (Blender's
    .tif, .tiff    TIFF, RGBA                      8 or 16       own image writer, as F12 saves)

Anything else is refused with this list, so ``--out x.pgn`` never writes an EXR under a wrong
name.  ``--color-depth 16`` applies to PNG and TIFF only.  This module imports no bpy.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Dict, Optional, Tuple


@dataclass(frozen=True)
class ImageFormat:
    name: str  # Blender's ``image_settings.file_format``; OPEN_EXR is the add-on's own writer
    label: str
    color_mode: str  # Blender's ``image_settings.color_mode``
    depths: Tuple[str, ...]  # the ``--color-depth`` values it takes; the first is the default

    @property
    def is_exr(self) -> bool:
        return self.name == "OPEN_EXR"

    def depth(self, wanted: Optional[str], flag: str = "--color-depth") -> str:
        """The colour depth to write; ValueError naming the value where the format has no such depth."""
        if wanted is None:
            return self.depths[0]
        wanted = str(wanted)
        if wanted not in self.depths:
            raise ValueError(f"{flag} {wanted}: {self.label} is written with "
                             f"{' or '.join(self.depths)} bits, not {wanted}")
        return wanted


EXR = ImageFormat("OPEN_EXR", "OpenEXR (float)", "RGBA", ("32",))
FORMATS: Dict[str, ImageFormat] = {
    ".exr": EXR,
    ".png": ImageFormat("PNG", "PNG", "RGBA", ("8", "16")),
    ".jpg": ImageFormat("JPEG", "JPEG", "RGB", ("8",)),
    ".jpeg": ImageFormat("JPEG", "JPEG", "RGB", ("8",)),
    ".tif": ImageFormat("TIFF", "TIFF", "RGBA", ("8", "16")),
    ".tiff": ImageFormat("TIFF", "TIFF", "RGBA", ("8", "16")),
}
JPEG_QUALITY = 90
DEPTHS = ("8", "16", "32")


def choices() -> str:
    return ", ".join(FORMATS)


def output_format(path, flag: str = "--out") -> ImageFormat:
    """The format of ``path`` by its extension (any case); ValueError naming the path and the
    choices for any other."""
    ext = os.path.splitext(os.fspath(path))[1].lower()
    fmt = FORMATS.get(ext)
    if fmt is None:
        what = f"extension {ext!r}" if ext else "no extension"
        raise ValueError(f"{flag} {os.fspath(path)!r} has {what}; the extension picks the format, one of "
                         f"{choices()}")
    return fmt
