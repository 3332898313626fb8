"""Named observation presets: which groups of bits an observation is made of.

A preset is a ``+``-joined list of parts: ``bow`` (visual words from local features) and
any global descriptor of :mod:`fabplace.descriptors` (``colour``, ``edge``, ``gist``,
``hog``, ``fs``, ...). ``bow+colour+edge`` is paper B's full combined descriptor.
"""
from __future__ import annotations

from .validation import check_choice

#: Presets offered by name on the command line (any valid combination also works).
OBSERVATION_PRESETS: dict[str, str] = {
    "bow": "visual words only (FAB-MAP's classic observation)",
    "colour": "RGB+HSL colour histogram only",
    "edge": "MPEG-7 edge histogram (local 4x4) only",
    "gist": "gist only",
    "hog": "HOG only",
    "fs": "Fourier signature only",
    "bow+colour": "words + colour histogram (paper B)",
    "bow+edge": "words + edge histogram (paper B)",
    "bow+colour+edge": "words + colour + edge histograms (paper B's full descriptor)",
    "bow+gist": "words + gist",
    "bow+hog": "words + HOG",
    "bow+fs": "words + Fourier signature",
}

#: Descriptor settings used by the presets where the descriptor's own default would make a
#: group much larger than the vocabulary (FAB-MAP has no per-bit weights, so a group's
#: influence grows with its bit count): gist on a 2x2 grid (128 values instead of 512),
#: Fourier signature over 16 row bands x 8 coefficients (128 instead of rows x 16).
PRESET_DESCRIPTOR_PARAMS: dict[str, dict] = {
    "gist": {"n_blocks": 2},
    "fs": {"k1": 8, "n_rows": 16},
}



def __getattr__(name: str):
    # BINARIZATION_MODES is binarize.MODES (one definition, in the lower module); it is
    # resolved on first access because importing binarize loads scikit-learn (seconds),
    # and this module must stay cheap to import (CLI choices, presets listing).
    if name == "BINARIZATION_MODES":
        from .binarize import MODES

        return MODES
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def parse_observations(spec: str) -> tuple[bool, list[str]]:
    """Split a preset into (uses visual words, descriptor names in order).

    Parameters
    ----------
    spec : str
        e.g. ``"bow+colour+edge"``.

    Raises
    ------
    ValueError
        Unknown part, repeated part, or empty preset.
    """
    parts = [p.strip() for p in str(spec).split("+") if p.strip()]
    if not parts:
        raise ValueError("empty observation preset; e.g. 'bow' or 'bow+colour'")
    if len(set(parts)) != len(parts):
        raise ValueError(f"observation preset {spec!r} repeats a part")
    if parts == ["bow"]:
        return True, []
    from .descriptors import DESCRIPTORS

    unknown = [p for p in parts if p != "bow" and p not in DESCRIPTORS]
    if unknown:
        raise ValueError(
            f"unknown observation part(s) {unknown} in {spec!r}; known: bow, {', '.join(sorted(DESCRIPTORS))}"
        )
    return "bow" in parts, [p for p in parts if p != "bow"]


def make_groups(names, *, binarization: str = "quantile_onehot", n_bins: int = 4, descriptor_params=None):
    """Unfitted :class:`~fabplace.encoder.DescriptorGroup` objects for descriptor names."""
    names = list(names)
    if not names:
        return []
    from .binarize import MODES, DescriptorBinarizer
    from .descriptors import make_descriptor
    from .encoder import DescriptorGroup

    check_choice("binarization", binarization, MODES)
    descriptor_params = {**PRESET_DESCRIPTOR_PARAMS, **(descriptor_params or {})}
    return [
        DescriptorGroup(make_descriptor(n, **descriptor_params.get(n, {})),
                        DescriptorBinarizer(mode=binarization, n_bins=n_bins), n)
        for n in names
    ]
