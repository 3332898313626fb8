"""Observation encoder: one image -> one binary observation vector.

The encoder is the only place that knows how an image becomes FAB-MAP evidence. Today the
observation is the bag of visual words (one bit per word). Later stages append further
groups of bits (global descriptors) *after* the word bits; the Chow-Liu tree and the
inference code only ever see the final binary vector, so they need no change.
"""
from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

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
        The binary observation vector (1 = observed): word bits first.
    words : ndarray of int64, shape (n_observed_words,)
        Sorted ids of the visual words seen (the sparse form of the word bits).
    features : Features
        The local features the words came from (kept for geometric verification).
    """

    bits: np.ndarray
    words: np.ndarray
    features: Features


class ObservationEncoder:
    """Turn images into binary FAB-MAP observations (bag of words).

    Parameters
    ----------
    extractor : SiftExtractor or OrbExtractor
        Local feature extractor.
    vocabulary : Vocabulary
        A fitted vocabulary whose descriptor kind matches the extractor.

    Notes
    -----
    ``n_bits`` is the length of every observation vector; the first
    ``vocabulary.n_words_`` bits are the visual words.
    """

    def __init__(self, extractor, vocabulary: Vocabulary):
        self.extractor = extractor
        self.vocabulary = vocabulary

    # -- shape --------------------------------------------------------------------------
    def _check(self) -> None:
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

    @property
    def n_words(self) -> int:
        """Number of visual-word bits."""
        self._check()
        return int(self.vocabulary.n_words_)

    @property
    def n_bits(self) -> int:
        """Length of the observation vector."""
        return self.n_words

    # -- encoding -----------------------------------------------------------------------
    def encode_features(self, features: Features) -> Observation:
        """Encode already extracted features.

        Parameters
        ----------
        features : Features
            Local features of one image (may be empty).

        Returns
        -------
        Observation
        """
        self._check()
        words = self.vocabulary.transform_words(features.descriptors)
        bits = np.zeros(self.n_bits, dtype=np.uint8)
        bits[words] = 1
        return Observation(bits=bits, words=words, features=features)

    def encode(self, image) -> Observation:
        """Encode one image (array or path).

        Parameters
        ----------
        image : ndarray of shape (H, W) or (H, W, 3), or path-like
            An RGB or grey image, or the path of an image file.

        Returns
        -------
        Observation
            An image without keypoints gives an all-zero observation, not an error.
        """
        if isinstance(image, (str, os.PathLike)):
            image = read_image(image)
        else:
            image = as_image(image)
        return self.encode_features(self.extractor.extract(image))

    def encode_many(
        self, images: Sequence, *, progress: bool = False, desc: str = "encoding"
    ) -> tuple[np.ndarray, list[Features]]:
        """Encode a sequence of images.

        Parameters
        ----------
        images : sequence of arrays or paths
        progress : bool
            Show a tqdm progress bar on stderr.

        Returns
        -------
        observations : ndarray of uint8, shape (n_images, n_bits)
        features : list of Features, length n_images
        """
        self._check()
        rows = np.zeros((len(images), self.n_bits), dtype=np.uint8)
        feats: list[Features] = []
        for i, image in enumerate(progress_bar(images, enabled=progress, desc=desc)):
            obs = self.encode(image)
            rows[i] = obs.bits
            feats.append(obs.features)
        return rows, feats

    # -- persistence --------------------------------------------------------------------
    def get_config(self) -> dict:
        """JSON-serialisable description (extractor and vocabulary parameters)."""
        self._check()
        return {
            "extractor": {"name": self.extractor.name, "params": self.extractor.get_params()},
            "vocabulary": {
                "n_words": int(self.vocabulary.n_words_),
                "metric": self.vocabulary.metric_,
                "descriptor_size": int(self.vocabulary.descriptor_size_),
            },
            "groups": ["bow"],
        }

    def save(self, path) -> Path:
        """Save extractor settings and vocabulary words to one ``.npz`` file (atomic)."""
        self._check()
        return save_npz(
            path,
            ENCODER_KIND,
            {"words": self.vocabulary.words_},
            format_version=ENCODER_VERSION,
            params=self.get_config(),
        )

    @classmethod
    def load(cls, path) -> "ObservationEncoder":
        """Load an encoder written by :meth:`save`.

        Raises
        ------
        FormatError
            If the file is missing, corrupt, of another kind or a newer version.
        """
        arrays, header = load_npz(path, ENCODER_KIND, max_version=ENCODER_VERSION, required=("words",))
        cfg = header["params"]
        try:
            ext = make_extractor(cfg["extractor"]["name"], **cfg["extractor"]["params"])
            vcfg = cfg["vocabulary"]
        except (KeyError, TypeError, ValueError) as exc:
            from .exceptions import FormatError

            raise FormatError(f"{path}: encoder header is incomplete ({exc})") from exc
        vocab = Vocabulary.from_words(arrays["words"], metric=vcfg["metric"])
        enc = cls(ext, vocab)
        enc._check()
        return enc
