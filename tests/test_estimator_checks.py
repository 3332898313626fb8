"""scikit-learn's estimator checks on fabplace's estimators, and their input-appropriate twins.

``parametrize_with_checks`` runs every check of ``sklearn.utils.estimator_checks`` on
Vocabulary, ChowLiuTree and DescriptorBinarizer (all three modes). The checks that cannot
apply are listed below with the reason, in strict mode: a listed check that starts passing
fails the run, so the list stays true. Most of them fail only because scikit-learn feeds
continuous 2-D X, while ChowLiuTree takes binary observations and Vocabulary.transform takes
one descriptor array per image; for those, the second half of this file runs the same
property on the input the estimator is made for.

The three estimators do not inherit from ``sklearn.base.BaseEstimator``: their base is
:mod:`fabplace.estimator`, so that loading them needs no scikit-learn. No check fails for that
reason (none is listed below as such); scikit-learn only warns when it collects the checks,
and that one warning is silenced here.

The descriptors (``fabplace.descriptors``) and feature extractors take images, not X, and are
not scikit-learn estimators; they are not checked here.
"""
from __future__ import annotations

import pickle
import warnings

import numpy as np
import pytest
import sklearn
from sklearn.base import BaseEstimator, TransformerMixin, clone
from sklearn.utils import get_tags

from fabplace.binarize import DescriptorBinarizer
from fabplace.chow_liu import ChowLiuTree
from fabplace.vocabulary import Vocabulary

if tuple(int(v) for v in sklearn.__version__.split(".")[:2]) < (1, 8):
    pytest.skip("expected_failed_checks with xfail_strict needs scikit-learn >= 1.8",
                allow_module_level=True)

from sklearn.utils.estimator_checks import parametrize_with_checks  # noqa: E402


# scikit-learn refuses to build the check list for an estimator that has ``transform`` but
# not TransformerMixin's tags. Vocabulary is not a transformer in scikit-learn's sense (see
# test_transformers_declare_transformer_tags), so its checks run on a subclass that adds
# only the mixin's tags.
class _VocabularyWithMixin(TransformerMixin, Vocabulary):
    pass


VOCABULARY = _VocabularyWithMixin
BINARIZER = DescriptorBinarizer

_MESSAGE = "raises a clear ValueError whose wording differs from scikit-learn's pattern"
_TYPE = "rejects a complex/object dtype with TypeError (fabplace's convention), not ValueError"
_SPARSE = "rejects sparse input, but with its own message"
_PER_IMAGE = "transform takes one descriptor array per image (a list), not a 2-D X"
_BINARY = "takes binary (0/1) observations; scikit-learn's X is continuous"

VOCABULARY_EXPECTED = {
    "check_fit_score_takes_y": _PER_IMAGE,
    "check_estimators_dtypes": _PER_IMAGE,
    "check_pipeline_consistency": _PER_IMAGE,
    "check_estimators_nan_inf": _PER_IMAGE,
    "check_estimators_pickle": _PER_IMAGE,
    "check_f_contiguous_array_estimator": _PER_IMAGE,
    "check_transformer_general": _PER_IMAGE,
    "check_transformer_preserve_dtypes": _PER_IMAGE + "; the output is uint8 word bits",
    "check_methods_sample_order_invariance": _PER_IMAGE,
    "check_methods_subset_invariance": _PER_IMAGE,
    "check_dict_unchanged": _PER_IMAGE,
    "check_fit_idempotent": _PER_IMAGE,
    "check_transformer_data_not_an_array": "accepts ndarrays and lists of them, not other "
                                           "array-likes",
    "check_n_features_in": "the descriptor length is descriptor_size_, not n_features_in_ "
                           "(reported)",
    "check_n_features_in_after_fitting": "no n_features_in_ (descriptor_size_); reported",
    "check_complex_data": _TYPE,
    "check_dtype_object": _TYPE,
    "check_estimator_sparse_tag": _SPARSE,
    "check_estimator_sparse_array": _SPARSE,
    "check_estimator_sparse_matrix": _SPARSE,
    "check_fit2d_1sample": _MESSAGE,
    "check_fit2d_predict1d": _MESSAGE,
}

CHOW_LIU_EXPECTED = {name: _BINARY for name in [
    "check_fit_score_takes_y", "check_estimators_overwrite_params",
    "check_dont_overwrite_parameters", "check_estimators_fit_returns_self",
    "check_readonly_memmap_input", "check_n_features_in_after_fitting",
    "check_positive_only_tag_during_fit", "check_estimators_dtypes", "check_pipeline_consistency",
    "check_estimators_nan_inf", "check_estimators_pickle", "check_f_contiguous_array_estimator",
    "check_methods_sample_order_invariance", "check_methods_subset_invariance",
    "check_dict_unchanged", "check_fit_idempotent", "check_fit_check_is_fitted",
    "check_n_features_in", "check_fit2d_predict1d",
]}
CHOW_LIU_EXPECTED.update({
    "check_complex_data": _TYPE,
    "check_dtype_object": _TYPE,
    "check_estimator_sparse_tag": _SPARSE,
    "check_estimator_sparse_array": _SPARSE,
    "check_estimator_sparse_matrix": _SPARSE,
    "check_estimators_empty_data_messages": _MESSAGE,
    "check_fit2d_1sample": _MESSAGE,
    "check_fit2d_1feature": _MESSAGE + " (a tree needs at least 2 words)",
})

BINARIZER_EXPECTED = {
    "check_transformer_preserve_dtypes": "the output is uint8 observation bits by design",
    "check_n_features_in_after_fitting": "transform refuses a wrong descriptor length with its "
                                         "own message",
    "check_complex_data": _TYPE,
    "check_dtype_object": _TYPE,
    "check_fit2d_1sample": _MESSAGE,
    "check_fit2d_predict1d": _MESSAGE,
    # by design: 0 columns fit to 0 bits (an empty group is defined; test_binarize.test_bad_inputs)
    "check_estimators_empty_data_messages": "fit on 0 columns is defined (0 bits), not an error",
}

ESTIMATORS = [
    VOCABULARY(n_words=3, max_iter=5, n_init=1, random_state=0),
    ChowLiuTree(),
    BINARIZER(),
    BINARIZER(mode="median"),
    BINARIZER(mode="nonzero"),
]


def _expected_failed_checks(estimator):
    if isinstance(estimator, Vocabulary):
        return VOCABULARY_EXPECTED
    if isinstance(estimator, ChowLiuTree):
        return CHOW_LIU_EXPECTED
    return BINARIZER_EXPECTED


with warnings.catch_warnings():
    # "Estimator X does not inherit from `sklearn.base.BaseEstimator`": by design, see above
    warnings.filterwarnings("ignore", message="Estimator .* does not inherit from",
                            category=UserWarning)
    _CHECKS = parametrize_with_checks(ESTIMATORS, expected_failed_checks=_expected_failed_checks,
                                      xfail_strict=True)


@_CHECKS
def test_sklearn_estimator_checks(estimator, check):
    check(estimator)


def test_transformers_declare_transformer_tags():
    """DescriptorBinarizer is a transformer (fit and transform take the same X). Vocabulary is
    not: ``fit`` takes stacked descriptors (n, D), ``transform`` one array per image, so
    TransformerMixin's ``fit_transform(X) = fit(X).transform(X)`` would be wrong for it.
    scikit-learn sees this through the tags (none of the three is a BaseEstimator)."""
    assert get_tags(DescriptorBinarizer()).transformer_tags is not None
    assert get_tags(Vocabulary()).transformer_tags is None
    assert get_tags(ChowLiuTree()).transformer_tags is None
    for cls in (DescriptorBinarizer, Vocabulary, ChowLiuTree):
        assert not issubclass(cls, (BaseEstimator, TransformerMixin)), cls


# ------------------------------------------------- the same properties, on fitting inputs
def _observations(n=60, V=10, seed=0):
    rng = np.random.default_rng(seed)
    base = rng.random((n, 1)) < 0.5  # one hidden cause, so words co-occur
    return ((rng.random((n, V)) < 0.15) | (base & (rng.random((n, V)) < 0.6))).astype(np.uint8)


def _images(n=6, seed=0, d=8):
    rng = np.random.default_rng(seed)
    return [rng.random((int(rng.integers(3, 9)), d)).astype(np.float32) for _ in range(n)]


def _tree_state(t):
    return [t.parent_, t.p_, t.p_given_parent_present_, t.p_given_parent_absent_]


def test_chow_liu_on_binary_input_follows_the_estimator_contract():
    X = _observations()
    est = ChowLiuTree(smoothing_eps=0.02)
    params = est.get_params()
    assert est.fit(X, y=np.arange(len(X))) is est  # y accepted and ignored; fit returns self
    assert est.get_params() == params  # fit does not overwrite parameters
    # fit is idempotent, and a refit of a clone gives the same tree
    first = [a.copy() for a in _tree_state(est)]
    for again in (est.fit(X), clone(est).fit(X)):
        for a, b in zip(first, _tree_state(again)):
            np.testing.assert_array_equal(a, b)
    # read-only and Fortran-ordered inputs give the same tree
    ro = X.copy()
    ro.setflags(write=False)
    for variant in (ro, np.asfortranarray(X), X.astype(bool), X.astype(np.float64)):
        for a, b in zip(first, _tree_state(ChowLiuTree(smoothing_eps=0.02).fit(variant))):
            np.testing.assert_array_equal(a, b)
    # pickling keeps the answers; log_joint is per row (order and subset invariant)
    back = pickle.loads(pickle.dumps(est))
    np.testing.assert_array_equal(back.log_joint(X), est.log_joint(X))
    perm = np.random.default_rng(1).permutation(len(X))
    np.testing.assert_array_equal(est.log_joint(X[perm]), est.log_joint(X)[perm])
    np.testing.assert_array_equal(est.log_joint(X[:7]), est.log_joint(X)[:7])
    # fitting does not depend on the row order either
    for a, b in zip(first, _tree_state(ChowLiuTree(smoothing_eps=0.02).fit(X[perm]))):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-15)
    assert est.n_words_ == X.shape[1]


def test_chow_liu_rejects_nan_and_inf():
    X = _observations().astype(np.float64)
    for bad in (np.nan, np.inf):
        Y = X.copy()
        Y[3, 2] = bad
        with pytest.raises(ValueError):
            ChowLiuTree().fit(Y)


def test_vocabulary_on_per_image_input_follows_the_estimator_contract():
    train = np.concatenate(_images(20, seed=3))
    est = Vocabulary(n_words=4, max_iter=10, n_init=1, random_state=0)
    params = est.get_params()
    assert est.fit(train, y=None) is est
    assert est.get_params() == params
    images = _images()
    out = est.transform(images)
    assert out.shape == (len(images), 4) and out.dtype == np.uint8
    state = dict(vars(est))
    est.transform(images)
    assert set(vars(est)) == set(state)  # transform changes no attribute
    assert all(vars(est)[k] is v for k, v in state.items())
    # fit is idempotent with a fixed seed, on a clone too
    for again in (est.fit(train), clone(est).fit(train)):
        np.testing.assert_array_equal(again.transform(images), out)
    # one row per image: order and subset invariant
    perm = [3, 0, 5, 1, 4, 2]
    np.testing.assert_array_equal(est.transform([images[i] for i in perm]), out[perm])
    np.testing.assert_array_equal(est.transform(images[:2]), out[:2])
    # pickling, read-only and Fortran-ordered input
    np.testing.assert_array_equal(pickle.loads(pickle.dumps(est)).transform(images), out)
    ro = [np.asfortranarray(x) for x in images]
    for x in ro:
        x.setflags(write=False)
    np.testing.assert_array_equal(est.transform(ro), out)


def test_vocabulary_rejects_nan_and_inf():
    images = _images()
    est = Vocabulary(n_words=3, max_iter=5, n_init=1, random_state=0).fit(np.concatenate(images))
    for bad in (np.nan, np.inf):
        broken = [x.copy() for x in images]
        broken[2][1, 3] = bad
        with pytest.raises(ValueError, match="NaN or infinite"):
            est.transform(broken)
        with pytest.raises(ValueError):
            Vocabulary(n_words=3, random_state=0).fit(np.concatenate(broken))
