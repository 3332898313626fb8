"""Observation encoder: one image -> one binary observation vector.

The encoder is the only place that knows how an image becomes FAB-MAP evidence: the bag
of visual words (one bit per word), followed by the bits of any global-descriptor groups
(each a descriptor plus a fitted binarizer). The Chow-Liu tree and the inference code only
ever see the final binary vector, so they need no change when groups are added.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .exceptions import NotFittedError
from .features import Features, make_extractor
from .images import as_image, read_image
from .io import load_npz, save_npz
from .progress import progress_bar
from .vocabulary import Vocabulary

logger = logging.getLogger(__name__)

ENCODER_KIND = "observation_encoder"
ENCODER_VERSION = 1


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

    Notes
    -----
    The observation layout is ``[words | group 0 | group 1 | ...]``; :meth:`group_slices`
    gives each part's bit range. The Chow-Liu tree and FAB-MAP see only the final vector.
    """

    def __init__(self, extractor=None, vocabulary: Vocabulary | None = None, groups: Sequence = ()):
        self.extractor = extractor
        self.vocabulary = vocabulary
        self.groups = list(groups)

    # -- shape --------------------------------------------------------------------------
    @property
    def uses_words(self) -> bool:
        """True when the observation starts with visual-word bits."""
        return self.extractor is not None and self.vocabulary is not None

    def _check(self) -> None:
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
        """The raw (float) descriptor of every group for one image."""
        return [np.asarray(g.descriptor.compute(image), dtype=np.float64) for g in self.groups]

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
            img = _load(img)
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
        """
        image = _load(image)
        features = self.extractor.extract(image) if self.uses_words else None
        return self.encode_features(features, image if self.groups else None)

    def encode_many(
        self, images: Sequence, *, progress: bool = False, desc: str = "encoding"
    ) -> tuple[np.ndarray, list]:
        """Encode a sequence of images.

        Parameters
        ----------
        images : sequence of arrays or paths
        progress : bool
            Show a tqdm progress bar on stderr.

        Returns
        -------
        observations : ndarray of uint8, shape (n_images, n_bits)
        features : list of Features (None entries without visual words), length n_images
        """
        rows = np.zeros((len(images), self.n_bits), dtype=np.uint8)
        feats: list = []
        for i, image in enumerate(progress_bar(images, enabled=progress, desc=desc)):
            obs = self.encode(image)
            rows[i] = obs.bits
            feats.append(obs.features)
        return rows, feats

    # -- persistence --------------------------------------------------------------------
    def get_config(self) -> dict:
        """JSON-serialisable description of the observation layout."""
        self._check()
        cfg: dict = {"preset": self.preset, "groups": [], "layout": {k: [v.start, v.stop] for k, v in self.group_slices().items()}}
        if self.uses_words:
            cfg["extractor"] = {"name": self.extractor.name, "params": self.extractor.get_params()}
            cfg["vocabulary"] = {
                "n_words": int(self.vocabulary.n_words_),
                "metric": self.vocabulary.metric_,
                "descriptor_size": int(self.vocabulary.descriptor_size_),
            }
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

        Raises
        ------
        FormatError
            If the file is missing, corrupt, of another kind or a newer version.
        """
        from .exceptions import FormatError

        arrays, header = load_npz(path, ENCODER_KIND, max_version=ENCODER_VERSION)
        cfg = header["params"]
        try:
            ext = vocab = None
            if "extractor" in cfg:
                if "words" not in arrays:
                    raise KeyError("words")
                ext = make_extractor(cfg["extractor"]["name"], **cfg["extractor"]["params"])
                vocab = Vocabulary.from_words(arrays["words"], metric=cfg["vocabulary"]["metric"])
            groups = []
            for k, gcfg in enumerate(cfg.get("groups", [])):
                if isinstance(gcfg, str):  # early files listed only ["bow"]
                    continue
                from .binarize import DescriptorBinarizer
                from .descriptors import make_descriptor

                prefix = f"group{k}."
                state = {n[len(prefix):]: a for n, a in arrays.items() if n.startswith(prefix)}
                groups.append(DescriptorGroup(
                    make_descriptor(gcfg["descriptor"]["name"], **gcfg["descriptor"]["params"]),
                    DescriptorBinarizer.from_state(gcfg["binarizer"], state),
                    gcfg["name"],
                ))
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(f"{path}: encoder file is incomplete or inconsistent ({exc})") from exc
        enc = cls(ext, vocab, groups)
        enc._check()
        return enc


def _load(image):
    if isinstance(image, (str, os.PathLike)):
        return read_image(image)
    return as_image(image)
