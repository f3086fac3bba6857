"""The reconstruction presets (Reconstruction > Presets): the table and how one is applied.

A preset names a filter, its radius (or None for the filter's own) and the values of its
parameters; applying it sets exactly those properties and resets the filter's other parameters
to their declared defaults, so a preset always gives the same filter whatever was set before.
"""
from .properties import FILTER_PARAM_PROPS, FILTER_PARAMS

# key: (label, tooltip, filter, radius or None for the filter's own, {parameter: value})
PRESETS = {
    "MATCH_CYCLES": ("Match Cycles", "Blackman-Harris of width 1.5 px, the same filter as Cycles' default",
                     "cycles-blackman-harris", None, {"cycles_width": 1.5}),
    "SHARP": ("Sharp", "Mitchell-Netravali with B = C = 1/3: sharp with little ringing",
              "mitchell", None, {"b": 1 / 3, "c": 1 / 3}),
    "CRISP": ("Crisp", "Lanczos 3 (windowed sinc, radius 3): the sharpest, rings on hard edges",
              "lanczos", 3.0, {"tau": 3.0}),
    "SMOOTH": ("Smooth", "Gaussian with the filter's own sigma and radius: soft, no ringing",
               "gaussian", None, {}),
}
PRESET_ITEMS = [(key, label, desc) for key, (label, desc, *_rest) in PRESETS.items()]


def apply_preset(cs, key: str) -> None:
    """Set ``cs`` (Scene.custom_sampling) to preset ``key``; ValueError for an unknown key."""
    if key not in PRESETS:
        raise ValueError(f"{key!r} is not a preset; choose one of {sorted(PRESETS)}")
    _label, _desc, filter_name, radius, params = PRESETS[key]
    cs.filter = filter_name  # resets the radius to the filter's own
    if radius is not None:
        cs.radius = radius
    wanted = dict(params)
    for name, prop in FILTER_PARAMS.get(filter_name, []):
        p = FILTER_PARAM_PROPS[prop][0]
        setattr(cs, prop, wanted.pop(name, p.default))
    if wanted:
        raise ValueError(f"preset {key!r}: {filter_name!r} has no parameter(s) {sorted(wanted)}")
