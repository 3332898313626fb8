"""What every global descriptor shares: the base class and the image-shape helpers.

- :class:`DescriptorBase`: ``get_params`` / ``set_params`` / ``repr`` / equality
  (:class:`fabplace.params.ParamsMixin`) plus the ``name`` and ``needs_colour`` attributes.
- :func:`image_hw`: the validated ``(H, W)`` of an ``image_shape`` argument.
- :func:`prepare_grey`: grey float64 image, homomorphically filtered on request
  (defined in :mod:`~fabplace.descriptors.homomorphic`, next to the filter).

Parameter checks are the package-wide ones of :mod:`fabplace.validation`.
"""
from __future__ import annotations

from ..params import ParamsMixin
from .homomorphic import prepare_grey

__all__ = ["DescriptorBase", "image_hw", "prepare_grey"]


def image_hw(image_shape) -> tuple[int, int]:
    """(H, W) of an image shape ``(H, W)`` or ``(H, W, C)``, validated.

    Parameters
    ----------
    image_shape : tuple of int
        ``(H, W)`` or ``(H, W, C)`` with ``C`` in 1, 3, 4.

    Returns
    -------
    (int, int)

    Raises
    ------
    TypeError
        Not a sequence of integers.
    ValueError
        Wrong length, channel count or a zero size.
    """
    try:
        shape = tuple(int(s) for s in image_shape)
    except TypeError as exc:
        raise TypeError(f"image_shape must be a tuple like (H, W); got {image_shape!r}") from exc
    if len(shape) not in (2, 3) or (len(shape) == 3 and shape[2] not in (1, 3, 4)):
        raise ValueError(f"image_shape must be (H, W) or (H, W, C); got {image_shape!r}")
    if shape[0] < 1 or shape[1] < 1:
        raise ValueError(f"image_shape has a zero size: {image_shape!r}")
    return shape[0], shape[1]


class DescriptorBase(ParamsMixin):
    """Base class of the global descriptors.

    Subclasses store their constructor arguments, define ``compute(image) -> (D,)
    float64`` and ``output_length(image_shape)``.

    Attributes
    ----------
    name : str
        Registry name (a key of :data:`fabplace.descriptors.DESCRIPTORS`).
    needs_colour : bool
        True for descriptors that only take RGB images; the observation encoder then gives
        them a grey frame as the neutral image R = G = B (``fabplace.encoder.descriptor_input``).
    """

    name: str = ""
    needs_colour: bool = False
