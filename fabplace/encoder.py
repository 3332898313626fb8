"""Observation encoder: one image -> one binary observation vector.

The encoder is the only place that knows how an image becomes FAB-MAP evidence: the bag
of visual words (one bit per word), followed by the bits of any global-descriptor groups
(each a descriptor plus a fitted binarizer). The Chow-Liu tree and the inference code only
ever see the final binary vector, so they need no change when groups are added.

Images from real cameras
------------------------
* **Working resolution.** Every image is brought to at most ``max_side`` pixels on its
  longer side before anything else (:mod:`fabplace.images`), so one huge photograph cannot
  take gigabytes; images at or under the bound are used exactly as they are.
* **Grey (monochrome) frames.** Visual words and the edge histogram work on grey
  intensity anyway. A descriptor that needs colour (``needs_colour``, e.g. the colour
  histogram) is given the *neutral* image R = G = B = grey (:func:`fabplace.images.as_rgb`),
  so its bits are those of an image with no saturation and no hue. The frame is encoded
  exactly as the same pixels stored as a three-channel file would be (the shared
  nordland set is such a grey-in-RGB set), and grey frames of one place agree with each
  other. The alternative, all-zero colour bits, is not "unobserved" to FAB-MAP: a 0 bit
  is evidence that the bin was *not* seen, and all-zero is a pattern no training image
  has (every quantile one-hot dimension fires exactly one bit). Measured with the default
  bundle on the shared sets converted to grey (recall at 100 % precision / top-1):
  lip6-outdoor 0.682 / 0.828 neutral, 0.469 / 0.836 all-zero (colour: 0.922 / 0.847);
  corridor 0.045 / 0.532 neutral, 0.045 / 0.495 all-zero (colour: 0.018 / 0.568). The
  ``bow`` bundle, blind to colour, gives 0.745 / 0.803 on grey lip6-outdoor and 0.018 /
  0.486 on grey corridor: for an all-monochrome camera it is the better choice at 100 %
  precision on lip6, the default the better one for top-1 on both (the neutral bits
  probably cost precision because every grey frame has the same hue and saturation bits
  and its grey histogram counts four times, as R, G, B and L).
* **Bad frames.** :meth:`ObservationEncoder.encode_batch` with ``on_bad_image="skip"``
  leaves an unreadable or unusable frame out (its row stays zero, its index is kept)
  and records why; every error names the file.
"""
from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import cv2
import numpy as np

from .choices import BAD_IMAGE_POLICIES  # declared once there
from .exceptions import FabplaceError, ImageError, NotFittedError
from .features import Features, make_extractor
from .images import DEFAULT_MAX_SIDE, ImageInfo, as_image, as_rgb, check_max_side, limit_side, read_image_info
from .io import HeaderParams, load_npz, save_npz
from .progress import progress_bar
from .threads import limit_threads
from .assignment import AssignmentRule
from .vocabulary import Vocabulary

logger = logging.getLogger(__name__)

ENCODER_KIND = "observation_encoder"
ENCODER_VERSION = 1

#: What :meth:`ObservationEncoder.encode_batch` does with a frame it cannot encode.


@dataclass(frozen=True)
class Observation:
    """What the encoder made of one image.

    Attributes
    ----------
    bits : ndarray of uint8, shape (n_bits,)
        The binary observation vector (1 = observed): word bits first, then the bits of
        each global-descriptor group in order.
    words : ndarray of int64, shape (n_observed_words,)
        Sorted ids of the visual words seen (the sparse form of the word bits).
    features : Features or None
        The local features the words came from (kept for geometric verification);
        None when the encoder uses no local features.
    """

    bits: np.ndarray
    words: np.ndarray
    features: Features | None


@dataclass
class EncodedImages:
    """What the encoder made of a sequence of images (:meth:`ObservationEncoder.encode_batch`).

    Attributes
    ----------
    observations : ndarray of uint8, shape (n_images, n_bits)
        One row per input image, in input order; the rows of skipped images are zero.
    features : list, length n_images
        Local features of each image (None without visual words, and for skipped images).
    skipped : dict of int to str
        Index of each skipped image -> the reason (one line naming the file).
    infos : list of ImageInfo or None, length n_images
        Stored and working size of each image (None for skipped images).
    max_side : int
        The working-resolution bound used (0 = none).
    """

    observations: np.ndarray
    features: list
    skipped: dict
    infos: list
    max_side: int

    @property
    def ok(self) -> np.ndarray:
        """bool ndarray of shape (n_images,): True where the image was encoded."""
        mask = np.ones(len(self.features), dtype=bool)
        mask[list(self.skipped)] = False
        return mask

    @property
    def n_downscaled(self) -> int:
        """Images shrunk to the working resolution."""
        return int(sum(1 for i in self.infos if i is not None and i.downscaled))


def descriptor_input(descriptor, image: np.ndarray) -> np.ndarray:
    """The image a global descriptor is given.

    Parameters
    ----------
    descriptor : object
        A global descriptor; one whose ``needs_colour`` attribute is True gets RGB.
    image : ndarray of uint8, shape (H, W) or (H, W, 3)

    Returns
    -------
    ndarray of uint8
        ``image``, or for a colour descriptor and a grey image the neutral RGB image
        R = G = B = grey (see the module notes on grey frames).
    """
    if np.ndim(image) == 2 and getattr(descriptor, "needs_colour", False):
        return as_rgb(image)
    return image


@dataclass
class DescriptorGroup:
    """A global image descriptor and the binarizer that turns it into observation bits.

    Attributes
    ----------
    descriptor : object
        Has ``name``, ``compute(image) -> (D,)`` and ``get_params()``
        (see :mod:`fabplace.descriptors`).
    binarizer : DescriptorBinarizer
        Fitted on training images by :meth:`ObservationEncoder.fit_groups`.
    name : str
        Group name in the observation layout (default: the descriptor's name).
    """

    descriptor: object
    binarizer: object
    name: str = ""

    def __post_init__(self):
        if not self.name:
            self.name = str(getattr(self.descriptor, "name", type(self.descriptor).__name__))

    @property
    def n_bits(self) -> int:
        """Bits this group adds (0 until the binarizer is fitted)."""
        return int(getattr(self.binarizer, "n_bits_", 0))


class ObservationEncoder:
    """Turn images into binary FAB-MAP observations.

    Parameters
    ----------
    extractor : SiftExtractor or OrbExtractor, optional
        Local feature extractor (None: no visual words, global descriptors only).
    vocabulary : Vocabulary, optional
        A fitted vocabulary whose descriptor kind matches the extractor.
    groups : sequence of DescriptorGroup, optional
        Global-descriptor groups whose bits follow the word bits.
    max_side : int, default DEFAULT_MAX_SIDE
        Working resolution: images whose longer side exceeds this many pixels are shrunk
        to it (aspect ratio kept) before encoding; 0 = no bound. Saved with the encoder.

    Notes
    -----
    The observation layout is ``[words | group 0 | group 1 | ...]``; :meth:`group_slices`
    gives each part's bit range. The Chow-Liu tree and FAB-MAP see only the final vector.
    Grey images are accepted by every preset (module notes).
    """

    def __init__(self, extractor=None, vocabulary: Vocabulary | None = None, groups: Sequence = (),
                 *, max_side: int = DEFAULT_MAX_SIDE):
        self.extractor = extractor
        self.vocabulary = vocabulary
        self.groups = list(groups)
        self.max_side = max_side

    # -- shape --------------------------------------------------------------------------
    @property
    def uses_words(self) -> bool:
        """True when the observation starts with visual-word bits."""
        return self.extractor is not None and self.vocabulary is not None

    def _check(self) -> None:
        check_max_side(self.max_side)
        if (self.extractor is None) != (self.vocabulary is None):
            raise ValueError("give both an extractor and a vocabulary, or neither")
        if not self.uses_words and not self.groups:
            raise ValueError("an encoder needs visual words, descriptor groups, or both")
        if self.uses_words:
            if not hasattr(self.vocabulary, "words_"):
                raise NotFittedError(
                    "This ObservationEncoder's vocabulary is not fitted yet. Fit the Vocabulary "
                    "or load a shipped one with ObservationEncoder.load(...)."
                )
            if int(self.vocabulary.descriptor_size_) != int(self.extractor.descriptor_size):
                raise ValueError(
                    f"vocabulary words have {self.vocabulary.descriptor_size_} dimensions but the "
                    f"{self.extractor.name} extractor gives {self.extractor.descriptor_size}"
                )
        for g in self.groups:
            if g.n_bits == 0:
                raise NotFittedError(
                    f"descriptor group {g.name!r} is not fitted yet; call fit_groups(training_images)"
                )

    @property
    def n_words(self) -> int:
        """Number of visual-word bits (0 without local features)."""
        return int(self.vocabulary.n_words_) if self.uses_words and hasattr(self.vocabulary, "n_words_") else 0

    @property
    def n_bits(self) -> int:
        """Length of the observation vector."""
        self._check()
        return self.n_words + sum(g.n_bits for g in self.groups)

    @property
    def preset(self) -> str:
        """The observation preset this encoder implements, e.g. ``"bow+colour+edge"``."""
        return "+".join((["bow"] if self.uses_words else []) + [g.name for g in self.groups])

    def group_slices(self) -> dict[str, slice]:
        """Bit range of each part of the observation: ``"bow"`` then each group's name."""
        self._check()
        out = {}
        start = 0
        if self.uses_words:
            out["bow"] = slice(0, self.n_words)
            start = self.n_words
        for g in self.groups:
            out[g.name] = slice(start, start + g.n_bits)
            start += g.n_bits
        return out

    # -- fitting the groups -------------------------------------------------------------
    def compute_descriptors(self, image) -> list[np.ndarray]:
        """The raw (float) descriptor of every group for one image (grey or RGB array)."""
        image = as_image(image)
        return [np.asarray(g.descriptor.compute(descriptor_input(g.descriptor, image)), dtype=np.float64)
                for g in self.groups]

    def load_image(self, image) -> tuple[np.ndarray, ImageInfo]:
        """An image (array or path) at the encoder's working resolution.

        Parameters
        ----------
        image : ndarray of shape (H, W) or (H, W, 3), or path-like

        Returns
        -------
        image : ndarray of uint8, shape (H', W') or (H', W', 3)
        info : ImageInfo
            Stored and working size.

        Raises
        ------
        ImageError
            Unreadable or invalid image (the message names the file).
        """
        max_side = check_max_side(self.max_side)
        if isinstance(image, (str, os.PathLike)):
            return read_image_info(image, max_side=max_side)
        img = as_image(image)
        out = as_image(limit_side(img, max_side))
        return out, ImageInfo(original_shape=tuple(img.shape[:2]), shape=tuple(out.shape[:2]))

    def fit_groups(self, images: Sequence, *, progress: bool = False) -> "ObservationEncoder":
        """Fit each group's binarizer on the descriptors of training images.

        Parameters
        ----------
        images : sequence of arrays or paths
            Training images (disjoint from the map you evaluate on).
        progress : bool

        Returns
        -------
        self
        """
        if not self.groups:
            return self
        if len(images) < 2:
            raise ValueError(f"fitting descriptor groups needs at least 2 images, got {len(images)}")
        per_group: list[list[np.ndarray]] = [[] for _ in self.groups]
        for img in progress_bar(images, enabled=progress, desc="global descriptors"):
            img = self.load_image(img)[0]
            for k, d in enumerate(self.compute_descriptors(img)):
                per_group[k].append(d)
        for g, rows in zip(self.groups, per_group):
            g.binarizer.fit(np.vstack(rows))
        return self

    # -- encoding -----------------------------------------------------------------------
    def encode_features(self, features: Features | None, image=None) -> Observation:
        """Encode already extracted features (and, for descriptor groups, the image).

        Parameters
        ----------
        features : Features or None
            Local features of one image (may be empty); ignored without visual words.
        image : ndarray, optional
            Needed when the encoder has descriptor groups.

        Returns
        -------
        Observation
        """
        self._check()
        parts = []
        words = np.zeros(0, dtype=np.int64)
        if self.uses_words:
            if features is None:
                raise ValueError("this encoder uses visual words: pass the image's features")
            words = self.vocabulary.transform_words(features.descriptors)
            wb = np.zeros(self.n_words, dtype=np.uint8)
            wb[words] = 1
            parts.append(wb)
        if self.groups:
            if image is None:
                raise ValueError("this encoder has descriptor groups: pass the image too")
            # a grey image is fine: colour descriptors see it as neutral RGB (descriptor_input)
            for g, d in zip(self.groups, self.compute_descriptors(image)):
                parts.append(np.asarray(g.binarizer.transform(d[None, :])[0], dtype=np.uint8))
        bits = np.concatenate(parts) if len(parts) > 1 else parts[0]
        return Observation(bits=bits, words=words, features=features if self.uses_words else None)

    def encode(self, image) -> Observation:
        """Encode one image (array or path).

        Parameters
        ----------
        image : ndarray of shape (H, W) or (H, W, 3), or path-like
            An RGB or grey image, or the path of an image file.

        Returns
        -------
        Observation
            An image without keypoints gives all-zero word bits, not an error.

        Raises
        ------
        ImageError
            The image cannot be read, or a descriptor cannot use it (e.g. too small); for a
            path the message names the file.
        """
        return self.encode_image(image)[0]

    def encode_image(self, image) -> tuple[Observation, np.ndarray, ImageInfo]:
        """Encode one image and also return it at the working resolution.

        Parameters
        ----------
        image : ndarray of shape (H, W) or (H, W, 3), or path-like

        Returns
        -------
        observation : Observation
        image : ndarray of uint8, shape (H', W') or (H', W', 3)
            The pixels encoded (for whole-image descriptors computed beside the bits).
        info : ImageInfo

        Raises
        ------
        ImageError
            As :meth:`encode`.
        """
        self._check()
        img, info = self.load_image(image)
        try:
            features = self.extractor.extract(img) if self.uses_words else None
            return self.encode_features(features, img if self.groups else None), img, info
        except (ImageError, ValueError, cv2.error) as exc:
            if isinstance(image, (str, os.PathLike)):
                raise ImageError(f"{image}: {_one_line(exc)}") from exc
            raise ImageError(_one_line(exc)) from exc

    # BLAS threads (quantisation) only on free CPUs: see fabplace.threads
    @limit_threads()
    def encode_batch(
        self, images: Sequence, *, on_bad_image: str = "error", progress: bool = False,
        desc: str = "encoding",
    ) -> EncodedImages:
        """Encode a sequence of images, optionally skipping the ones that cannot be encoded.

        Parameters
        ----------
        images : sequence of arrays or paths
        on_bad_image : {"error", "skip"}, default "error"
            ``"error"``: the first unreadable or unusable image raises :class:`ImageError`
            naming it. ``"skip"``: log a warning naming the file and the reason, leave its
            row zero and go on; :attr:`EncodedImages.skipped` lists it.
        progress : bool
            Show a tqdm progress bar on stderr.
        desc : str
            Progress-bar label.

        Returns
        -------
        EncodedImages
        """
        if on_bad_image not in BAD_IMAGE_POLICIES:
            raise ValueError(f"on_bad_image must be one of {BAD_IMAGE_POLICIES}, got {on_bad_image!r}")
        rows = np.zeros((len(images), self.n_bits), dtype=np.uint8)
        feats: list = []
        infos: list = []
        skipped: dict[int, str] = {}
        for i, image in enumerate(progress_bar(images, enabled=progress, desc=desc)):
            try:
                obs, _, info = self.encode_image(image)
            except (FabplaceError, ValueError, cv2.error) as exc:
                reason = bad_image_reason(image, i, exc)
                if on_bad_image == "error":
                    if isinstance(exc, ImageError) and isinstance(image, (str, os.PathLike)):
                        raise
                    raise ImageError(reason) from exc
                logger.warning("skipping a bad image: %s", reason)
                skipped[i] = reason
                feats.append(None)
                infos.append(None)
                continue
            rows[i] = obs.bits
            feats.append(obs.features)
            infos.append(info)
        if skipped:
            logger.warning("%d of %d images skipped (on_bad_image='skip')", len(skipped), len(images))
        return EncodedImages(observations=rows, features=feats, skipped=skipped, infos=infos,
                             max_side=check_max_side(self.max_side))

    def encode_many(
        self, images: Sequence, *, progress: bool = False, desc: str = "encoding"
    ) -> tuple[np.ndarray, list]:
        """Encode a sequence of images; the first bad image raises (see :meth:`encode_batch`).

        Parameters
        ----------
        images : sequence of arrays or paths
        progress : bool
            Show a tqdm progress bar on stderr.

        Returns
        -------
        observations : ndarray of uint8, shape (n_images, n_bits)
        features : list of Features (None entries without visual words), length n_images

        Raises
        ------
        ImageError
            An image cannot be read or encoded; the message names the file.
        """
        batch = self.encode_batch(images, on_bad_image="error", progress=progress, desc=desc)
        return batch.observations, batch.features

    def fingerprint(self) -> str:
        """SHA-256 (hex) of everything that decides this encoder's bits.

        The configuration (extractor and descriptor parameters, layout, working resolution),
        the vocabulary words and every binariser's fitted state: two encoders with the same
        fingerprint give the same observation for the same image. Caches of encodings
        (:mod:`fabplace.batch_encoding`) and checkpoints of runs are keyed by it.

        Returns
        -------
        str
            64 hex digits.
        """
        h = hashlib.sha256()
        h.update(json.dumps(self.get_config(), sort_keys=True, default=str).encode())
        if self.uses_words:
            words = np.ascontiguousarray(self.vocabulary.words_)
            h.update(str(words.dtype).encode() + str(words.shape).encode() + words.tobytes())
        for g in self.groups:
            for name, arr in sorted(g.binarizer.get_state().items()):
                a = np.ascontiguousarray(arr)
                h.update(name.encode() + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
        return h.hexdigest()

    # -- persistence --------------------------------------------------------------------
    def get_config(self) -> dict:
        """JSON-serialisable description of the observation layout."""
        self._check()
        cfg: dict = {"preset": self.preset, "groups": [],
                     "layout": {k: [v.start, v.stop] for k, v in self.group_slices().items()},
                     "image": {"max_side": check_max_side(self.max_side)}}
        if self.uses_words:
            cfg["extractor"] = {"name": self.extractor.name, "params": self.extractor.get_params()}
            cfg["vocabulary"] = {
                "n_words": int(self.vocabulary.n_words_),
                "metric": self.vocabulary.metric_,
                "descriptor_size": int(self.vocabulary.descriptor_size_),
            }
            rule = self.vocabulary.assignment_rule
            if rule.assignment != "hard":
                # written only when not hard, so hard encoders keep their header (and the
                # cache fingerprints made from it); absent = hard, as in older files
                cfg["vocabulary"]["assignment"] = rule.to_dict()
        for g in self.groups:
            cfg["groups"].append({
                "name": g.name,
                "descriptor": {"name": g.descriptor.name, "params": g.descriptor.get_params()},
                "binarizer": g.binarizer.get_params(),
                "n_bits": g.n_bits,
            })
        return cfg

    def save(self, path) -> Path:
        """Save extractor settings, vocabulary words and fitted groups to one ``.npz`` (atomic)."""
        self._check()
        arrays = {}
        if self.uses_words:
            arrays["words"] = self.vocabulary.words_
        for k, g in enumerate(self.groups):
            for name, arr in g.binarizer.get_state().items():
                arrays[f"group{k}.{name}"] = arr
        return save_npz(path, ENCODER_KIND, arrays, format_version=ENCODER_VERSION, params=self.get_config())

    @classmethod
    def load(cls, path) -> "ObservationEncoder":
        """Load an encoder written by :meth:`save`.

        Every part of the header is checked before the encoder is built: the extractor and
        descriptor parameters (by building them and validating their settings), the
        vocabulary words against their metric and size, each binarizer's state, and the
        stored observation layout against the one the parts give.

        Raises
        ------
        FormatError
            If the file is missing, corrupt, of another kind or a newer version, or its
            parts are incomplete or inconsistent. The message names the file.
        """
        from .exceptions import FormatError

        arrays, header = load_npz(path, ENCODER_KIND, max_version=ENCODER_VERSION)
        cfg = HeaderParams(header["params"], path)
        try:
            ext, vocab = _saved_words(cfg, arrays, path)
            groups = _saved_groups(cfg, arrays, path)
            # files written before the working-resolution bound existed get the default
            max_side = cfg.section("image", default={}).integer("max_side", low=0, default=DEFAULT_MAX_SIDE)
            enc = cls(ext, vocab, groups, max_side=max_side)
            enc._check()
            layout = {k: [v.start, v.stop] for k, v in enc.group_slices().items()}
        except FormatError as exc:
            msg = str(exc)
            raise FormatError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from exc
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(f"{path}: encoder file is incomplete or inconsistent ({exc})") from exc
        if "layout" in cfg and cfg.raw("layout") != layout:
            raise FormatError(f"{path}: stored observation layout {str(cfg.raw('layout'))[:80]} "
                              f"disagrees with its parts ({layout})")
        if "preset" in cfg and cfg.raw("preset") != enc.preset:
            raise FormatError(f"{path}: stored preset {str(cfg.raw('preset'))[:40]!r} disagrees "
                              f"with its parts ({enc.preset!r})")
        return enc


def _saved_words(cfg, arrays, path):
    """(extractor, vocabulary) of a saved encoder, or (None, None) without visual words."""
    from .exceptions import FormatError

    if "extractor" not in cfg:
        return None, None
    ecfg = cfg.section("extractor")
    name = ecfg.string("name")
    params = ecfg.section("params", default={}).params
    vcfg = cfg.section("vocabulary")
    metric = vcfg.choice("metric", ("euclidean", "hamming"))
    if "words" not in arrays:
        raise FormatError(f"{path}: encoder with visual words lacks the 'words' array")
    words = arrays["words"]
    expected = np.uint8 if metric == "hamming" else np.float32
    if words.dtype != expected or words.ndim != 2:
        raise FormatError(f"{path}: {metric} vocabulary words must be a 2-D "
                          f"{np.dtype(expected)} array, got {words.dtype} of shape {words.shape}")
    for key, size in (("n_words", words.shape[0]), ("descriptor_size", words.shape[1])):
        if vcfg.integer(key, low=1, default=size) != size:
            raise FormatError(f"{path}: header says vocabulary.{key} = {vcfg.raw(key)} but the "
                              f"words array has shape {words.shape}")
    ext = make_extractor(name, **params)
    # Extractors check their settings when they first run; run a copy once on a blank
    # 16 x 16 image (min_side 0: no upsampling, ~2 ms) so a bad value fails here, naming
    # the file, and not on the first real image.
    ext.upsample_factor((1, 1))
    make_extractor(name, **{**params, "min_side": 0}).extract(np.zeros((16, 16), np.uint8))
    rule = AssignmentRule.from_dict(vcfg.raw("assignment", None))  # older files: hard
    return ext, Vocabulary.from_words(words, metric=metric, assignment=rule)


def _saved_groups(cfg, arrays, path) -> list:
    """The fitted descriptor groups of a saved encoder."""
    from .binarize import DescriptorBinarizer
    from .descriptors import make_descriptor
    from .exceptions import FormatError

    entries = cfg.raw("groups", [])
    if not isinstance(entries, list):
        raise FormatError(f"{path}: header 'groups' must be a list, got {type(entries).__name__}")
    groups = []
    for k, entry in enumerate(entries):
        if isinstance(entry, str):  # early files listed only ["bow"]
            continue
        g = HeaderParams(entry, path, f"groups[{k}]")
        dcfg = g.section("descriptor")
        descriptor = make_descriptor(dcfg.string("name"),
                                     **dcfg.section("params", default={}).params)
        # descriptors check their settings lazily; output_length runs those checks
        descriptor.output_length((480, 640, 3))
        prefix = f"group{k}."
        state = {n[len(prefix):]: a for n, a in arrays.items() if n.startswith(prefix)}
        binarizer = DescriptorBinarizer.from_state(g.section("binarizer").params, state)
        group = DescriptorGroup(descriptor, binarizer, g.string("name"))
        if g.integer("n_bits", low=0, default=group.n_bits) != group.n_bits:
            raise FormatError(f"{path}: group {group.name!r} says {g.raw('n_bits')} bits, its "
                              f"binarizer gives {group.n_bits}")
        groups.append(group)
    return groups


def bad_image_reason(image, index: int, exc: BaseException) -> str:
    """One line saying which image failed and why (the file name, or its index for arrays)."""
    text = _one_line(exc)
    if isinstance(image, (str, os.PathLike)):
        return text if str(image) in text else f"{image}: {text}"
    return f"image {index}: {text}"


def _one_line(exc: BaseException) -> str:
    """An exception as one line (OpenCV's messages span several)."""
    text = " ".join(str(exc).split())
    return text or type(exc).__name__
