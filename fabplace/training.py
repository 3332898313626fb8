"""Training the models an observation needs: vocabulary, encoder, Chow-Liu tree."""
from __future__ import annotations

import logging
import platform
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from .chow_liu import ChowLiuTree
from .encoder import ObservationEncoder
from .exceptions import FormatError
from .features import make_extractor
from .images import read_image
from .io import load_observations
from .progress import progress_bar
from .vocabulary import Vocabulary

logger = logging.getLogger(__name__)

DEFAULT_MODEL_NAME = "default"


@dataclass
class Models:
    """Everything needed to turn images into FAB-MAP inputs.

    Attributes
    ----------
    encoder : ObservationEncoder
    tree : ChowLiuTree
    training_observations : ndarray of uint8, shape (n_train, n_bits)
        The observations the tree was learnt from (samples for the sampled new place).
    source : str
        Where the models came from (for reports).
    adaptation : dict or None
        Set by :func:`adapt_models`: what the binarisers and tree were refitted on.
    """

    encoder: ObservationEncoder
    tree: ChowLiuTree
    training_observations: np.ndarray
    source: str
    adaptation: dict | None = None


def train_models(
    images: Sequence,
    *,
    observations: str = "bow",
    binarization: str = "quantile_onehot",
    n_bins: int = 4,
    extractor: str = "sift",
    extractor_params: dict | None = None,
    n_words: int = 1500,
    max_descriptors: int = 200_000,
    smoothing_eps: float = 0.01,
    random_state=0,
    progress: bool = False,
) -> Models:
    """Train vocabulary and Chow-Liu tree on a list of images.

    Parameters
    ----------
    images : sequence of paths or arrays
        Training images; keep them disjoint from the map you will evaluate on.
    observations : str
        Observation preset, e.g. ``"bow"`` or ``"bow+colour"`` (:mod:`fabplace.presets`).
    binarization : {"quantile_onehot", "median", "nonzero"}
        How global descriptors become bits.
    n_bins : int
        Bins per dimension for ``quantile_onehot``.
    extractor : {"sift", "orb"}
    extractor_params : dict, optional
    n_words : int
        Vocabulary size.
    max_descriptors : int
        Descriptors subsampled (seeded) for clustering.
    smoothing_eps : float
        Chow-Liu probability smoothing.
    random_state : int
    progress : bool

    Returns
    -------
    Models
    """
    use_words, names, images = _training_inputs(images, observations)
    ext = vocab = None
    feats = [None] * len(images)
    if use_words:
        ext = make_extractor(extractor, **(extractor_params or {}))
        feats = [ext.extract(img) for img in progress_bar(images, enabled=progress, desc="features")]
        descriptors = [f.descriptors for f in feats if f.n]
        n_desc = sum(len(d) for d in descriptors)
        logger.info("training vocabulary: %d words from %d descriptors of %d images", n_words, n_desc, len(images))
        vocab = Vocabulary(n_words, max_descriptors=max_descriptors, random_state=random_state).fit(descriptors)
    encoder = _fit_encoder(ext, vocab, names, binarization, n_bins, images, progress)
    return _fit_tree(encoder, images, feats, smoothing_eps, f"trained on {len(images)} images ({observations})")


def extend_models(
    models: "Models",
    images: Sequence,
    *,
    observations: str,
    binarization: str = "quantile_onehot",
    n_bins: int = 4,
    smoothing_eps: float = 0.01,
    progress: bool = False,
) -> "Models":
    """Keep a trained vocabulary, add global-descriptor groups, learn a new tree.

    Parameters
    ----------
    models : Models
        Source of the extractor and vocabulary (e.g. the shipped models).
    images : sequence of paths or arrays
        Training images for the binarizers and the tree (disjoint from the map).
    observations : str
        Observation preset; ``bow`` in it reuses the vocabulary.

    Returns
    -------
    Models
    """
    use_words, names, images = _training_inputs(images, observations)
    ext = models.encoder.extractor if use_words else None
    vocab = models.encoder.vocabulary if use_words else None
    if use_words and ext is None:
        raise ValueError(f"{models.source} has no visual words to reuse for {observations!r}")
    encoder = _fit_encoder(ext, vocab, names, binarization, n_bins, images, progress)
    feats = [ext.extract(img) for img in images] if use_words else [None] * len(images)
    return _fit_tree(encoder, images, feats, smoothing_eps,
                     f"{models.source} words + {observations} groups/tree trained on {len(images)} images")


def adapt_models(models: "Models", map_images: Sequence, *, progress: bool = False,
                 what: str = "map") -> "Models":
    """Fit the models to the map they serve: same words, binarisers and tree from the map side.

    The vocabulary (and extractor) of ``models`` is kept; the global-descriptor binarizers
    and the Chow-Liu tree are refitted on ``map_images`` only. Pass the map side (a
    reference traverse), never the queries: the adapted models must not have seen them.

    Parameters
    ----------
    models : Models
        e.g. the shipped models.
    map_images : sequence of paths or arrays
        The images the map is built from.
    progress : bool
    what : str
        How to name the images in reports (e.g. ``"reference run"``).

    Returns
    -------
    Models
        With ``adaptation`` recording what was refitted and on how many images; its
        ``training_observations`` are the map's own observations (so the sampled new place,
        which must not see the map, is refused by :func:`fabplace.evaluation.protocol.build_fabmap`
        callers that check it).
    """
    adapted = extend_models(models, map_images, observations=models.encoder.preset, progress=progress)
    adapted.source = f"{models.source}, adapted to the {what} ({len(map_images)} images)"
    adapted.adaptation = {
        "fitted_on": what, "n_images": len(map_images), "kept": "vocabulary" if models.encoder.uses_words else "",
        "refitted": ["binarizers", "chow_liu_tree"], "base_models": models.source,
    }
    return adapted


def observation_bits(encoder: ObservationEncoder, words, raw) -> np.ndarray:
    """The observation ``encoder`` makes of a frame from its words and raw global descriptors.

    Parameters
    ----------
    encoder : ObservationEncoder
        Fitted.
    words : array-like of int, shape (n_seen,)
        Ids of the visual words seen (ignored without words).
    raw : sequence of ndarray of float
        The raw descriptor of each group, in ``encoder.groups`` order (group k: (D_k,)).

    Returns
    -------
    ndarray of uint8, shape (encoder.n_bits,)
        Equal to ``encoder.encode(image).bits`` for the image the parts came from.
    """
    parts = []
    if encoder.uses_words:
        wb = np.zeros(encoder.n_words, dtype=np.uint8)
        wb[np.asarray(words, dtype=np.int64)] = 1
        parts.append(wb)
    if len(raw) != len(encoder.groups):
        raise ValueError(f"got {len(raw)} raw descriptors for an encoder with {len(encoder.groups)} groups")
    for g, d in zip(encoder.groups, raw):
        parts.append(np.asarray(g.binarizer.transform(np.asarray(d, dtype=np.float64)[None, :])[0], dtype=np.uint8))
    if not parts:
        raise ValueError("the encoder has neither visual words nor descriptor groups")
    return np.concatenate(parts) if len(parts) > 1 else parts[0]


def fit_models_to_frames(models: "Models", words: Sequence, raw: Sequence, *, what: str = "frames",
                         smoothing_eps: float = 0.01) -> "Models":
    """Refit the binarizers and the Chow-Liu tree on frames already encoded (online adaptation).

    The extractor, vocabulary and descriptors of ``models`` are kept; each group gets a
    fresh binarizer with the same parameters, fitted on the frames' raw descriptors; the
    tree is learnt from the frames' observations under the refitted binarizers.

    Parameters
    ----------
    models : Models
    words : sequence of int arrays, length n
        Visual-word ids of each frame.
    raw : sequence, length n, of sequences of float arrays
        Raw descriptor of each group for each frame.
    what : str
        How to name the frames in reports.
    smoothing_eps : float
        Chow-Liu probability smoothing (as :func:`train_models`).

    Returns
    -------
    Models
        ``training_observations`` are the frames' own observations; ``adaptation`` says
        what was refitted.
    """
    import copy

    from .binarize import DescriptorBinarizer
    from .encoder import DescriptorGroup

    n = len(words)
    if len(raw) != n:
        raise ValueError(f"{n} word lists but {len(raw)} raw descriptor lists")
    if n < 2:
        raise ValueError(f"refitting the models needs at least 2 frames, got {n}")
    base = models.encoder
    groups = []
    for k, g in enumerate(base.groups):
        binarizer = DescriptorBinarizer(**g.binarizer.get_params())
        binarizer.fit(np.vstack([np.asarray(r[k], dtype=np.float64) for r in raw]))
        groups.append(DescriptorGroup(copy.deepcopy(g.descriptor), binarizer, g.name))
    encoder = ObservationEncoder(base.extractor, base.vocabulary, groups, max_side=base.max_side)
    X = np.vstack([observation_bits(encoder, w, r) for w, r in zip(words, raw)]).astype(np.uint8)
    logger.info("refitting the Chow-Liu tree over %d bits on %d %s", X.shape[1], n, what)
    tree = ChowLiuTree(smoothing_eps=smoothing_eps).fit(X)
    refitted = (["binarizers"] if groups else []) + ["chow_liu_tree"]
    return Models(encoder=encoder, tree=tree, training_observations=X,
                  source=f"{models.source}, adapted to the {what} ({n} frames)",
                  adaptation={"fitted_on": what, "n_images": n, "kept": "vocabulary" if base.uses_words else "",
                              "refitted": refitted, "base_models": models.source})


def _training_inputs(images, observations: str) -> tuple[bool, list, list]:
    """Check the image count, parse the observation preset and read the images.

    Returns
    -------
    use_words : bool
        Whether the preset has visual words.
    names : list of str
        Its global-descriptor groups.
    images : list of ndarray
        The images, read from their paths (arrays are passed through).
    """
    from .presets import parse_observations

    if len(images) < 2:
        raise ValueError(f"need at least 2 training images, got {len(images)}")
    use_words, names = parse_observations(observations)
    images = [read_image(img) if not isinstance(img, np.ndarray) else img for img in images]
    return use_words, names, images


def _fit_encoder(ext, vocab, names, binarization, n_bins, images, progress) -> ObservationEncoder:
    """An encoder over ``ext`` / ``vocab`` whose descriptor groups are fitted on ``images``."""
    from .presets import make_groups

    encoder = ObservationEncoder(ext, vocab, make_groups(names, binarization=binarization, n_bins=n_bins))
    encoder.fit_groups(images, progress=progress)
    return encoder


def _fit_tree(encoder, images, feats, smoothing_eps, source) -> "Models":
    X = np.zeros((len(images), encoder.n_bits), dtype=np.uint8)
    for i, (img, f) in enumerate(zip(images, feats)):
        X[i] = encoder.encode_features(f, img if encoder.groups else None).bits
    logger.info("training Chow-Liu tree over %d bits from %d images", X.shape[1], X.shape[0])
    tree = ChowLiuTree(smoothing_eps=smoothing_eps).fit(X)
    return Models(encoder=encoder, tree=tree, training_observations=X, source=source)


def shipped_model_dir() -> Path:
    """Folder of the shipped vocabularies.

    Installed copies carry them as ``fabplace/vocab/`` (the repository's ``vocab/`` mapped as
    package data); an editable install or a source checkout reads the repository's ``vocab/``.
    """
    here = Path(__file__).resolve().parent
    for candidate in (here / "vocab", here.parent / "vocab"):
        if (candidate / f"{DEFAULT_MODEL_NAME}.encoder.npz").exists():
            return candidate
    return here.parent / "vocab"


def load_models(directory=None, name: str = DEFAULT_MODEL_NAME) -> Models:
    """Load ``NAME.encoder.npz``, ``NAME.tree.npz`` and ``NAME.train.npz`` from a folder.

    Parameters
    ----------
    directory : path-like, optional
        Defaults to the shipped ``vocab/``.
    name : str
        File stem.

    Raises
    ------
    FormatError
        A file is missing, unreadable or invalid, or the three disagree on the number of
        observation bits; the message names the file (or the bundle).
    """
    directory = Path(directory) if directory is not None else shipped_model_dir()
    encoder = ObservationEncoder.load(directory / f"{name}.encoder.npz")
    tree = ChowLiuTree.load(directory / f"{name}.tree.npz")
    X, _ = load_observations(directory / f"{name}.train.npz")
    if tree.n_words_ != encoder.n_bits or X.shape[1] != encoder.n_bits:
        raise FormatError(
            f"models {directory / name}.*.npz disagree: encoder has {encoder.n_bits} bits, tree "
            f"{tree.n_words_}, training observations {X.shape[1]}"
        )
    return Models(encoder=encoder, tree=tree, training_observations=X, source=str(directory / name))


def library_versions() -> dict[str, str]:
    """Versions of the libraries whose results a training depends on.

    The same recipe and seed give other words on other versions (scikit-learn's k-means,
    OpenCV's SIFT, the BLAS under numpy): the shipped bundle of 2026-12-13 could not be
    rebuilt bit for bit on the versions of 2026-12-21. Saved with every trained bundle.
    """
    from importlib import metadata

    out = {"python": platform.python_version()}
    for dist in ("numpy", "scipy", "scikit-learn", "opencv-python-headless", "numba"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "absent"
    return out


def save_models(models: Models, directory, name: str = DEFAULT_MODEL_NAME, *, params: dict | None = None) -> list[Path]:
    """Write the three files :func:`load_models` reads.

    ``params`` (JSON-ready) go into the training observations' header, with the library
    versions of :func:`library_versions` under ``"trained_with"``.
    """
    from .io import save_observations

    directory = Path(directory)
    params = {**(params or {}), "trained_with": library_versions()}
    return [
        models.encoder.save(directory / f"{name}.encoder.npz"),
        models.tree.save(directory / f"{name}.tree.npz"),
        save_observations(directory / f"{name}.train.npz", models.training_observations, params=params),
    ]
