"""fabplace.estimator: scikit-learn's estimator contract without scikit-learn.

Two halves: the base on its own (parameters as stored, nested names, errors, repr, tags
equal to scikit-learn's), and scikit-learn's tools on fabplace's estimators by duck typing
(``clone``, ``Pipeline``, ``GridSearchCV``, ``set_output``). Whether loading models imports
scikit-learn is checked in test_startup.py (fresh processes).
"""
from __future__ import annotations

import math
import types

import numpy as np
import pytest
import sklearn
from sklearn.base import BaseEstimator, TransformerMixin, clone
from sklearn.model_selection import GridSearchCV
from sklearn.pipeline import Pipeline
from sklearn.utils import get_tags

from fabplace.binarize import DescriptorBinarizer
from fabplace.chow_liu import ChowLiuTree
from fabplace.estimator import EstimatorBase, TransformerBase, init_param_names
from fabplace.vocabulary import Vocabulary


class _Leaf(EstimatorBase):
    def __init__(self, *, alpha=1.0, names=("a", "b"), tol=math.nan):
        self.alpha = alpha
        self.names = names
        self.tol = tol


class _Outer(EstimatorBase):
    def __init__(self, inner=None, *, zeta=0):
        self.inner = inner
        self.zeta = zeta


class _Bits(TransformerBase):
    def __init__(self, *, shift=0):
        self.shift = shift

    def fit(self, X, y=None):
        self.n_features_in_ = np.asarray(X).shape[1]
        self.y_seen_ = y is not None
        return self

    def transform(self, X):
        out = (np.asarray(X) > self.shift).astype(np.uint8)
        return self._wrap_output(out, X)

    def get_feature_names_out(self, input_features=None):
        return np.asarray([f"b{i}" for i in range(self.n_features_in_)])


def _descriptors(n=40, d=5, seed=0):
    return np.random.default_rng(seed).random((n, d))


# ------------------------------------------------------------------ the base on its own
def test_get_params_returns_the_stored_objects_sorted_and_nested():
    names = ["x", "y"]  # a list: a converting get_params would return a new or other object
    leaf = _Leaf(alpha=np.float32(2.5), names=names)
    params = leaf.get_params()
    assert list(params) == ["alpha", "names", "tol"]
    assert params["names"] is names and params["alpha"] is leaf.alpha
    outer = _Outer(leaf, zeta=3)
    deep = outer.get_params()
    assert deep["inner"] is leaf and deep["inner__names"] is names and deep["zeta"] == 3
    assert set(outer.get_params(deep=False)) == {"inner", "zeta"}
    # a class as value is a parameter, not a nested estimator
    assert set(_Outer(_Leaf).get_params()) == {"inner", "zeta"}


def test_set_params_plain_nested_and_errors():
    outer = _Outer(_Leaf(), zeta=1)
    assert outer.set_params() is outer
    assert outer.set_params(zeta=5, inner__alpha=0.5) is outer
    assert outer.zeta == 5 and outer.inner.alpha == 0.5
    # replacing the nested estimator and setting its parameter in one call
    new_leaf = _Leaf()
    outer.set_params(inner=new_leaf, inner__tol=0.1)
    assert outer.inner is new_leaf and new_leaf.tol == 0.1
    with pytest.raises(ValueError, match=r"Invalid parameter 'speed' for estimator .*"
                                         r"Valid parameters are: \['inner', 'zeta'\]"):
        outer.set_params(speed=1)
    with pytest.raises(ValueError, match="Invalid parameter 'beta'"):
        outer.set_params(inner__beta=1)


def test_param_names_follow_the_signature_and_refuse_varargs():
    assert init_param_names(_Outer) == ["inner", "zeta"]
    assert _Outer._get_param_names() == ["inner", "zeta"]
    assert _Leaf._get_param_names() == ["alpha", "names", "tol"]
    assert EstimatorBase._get_param_names() == []

    class Varargs(EstimatorBase):
        def __init__(self, *values):
            self.values = values

    class Kwargs(EstimatorBase):
        def __init__(self, a=1, **extra):
            self.a = a

    with pytest.raises(RuntimeError, match=r"Varargs.__init__ takes \*values"):
        Varargs._get_param_names()
    assert Kwargs._get_param_names() == ["a"]
    # the three estimators: the same names scikit-learn's BaseEstimator would give
    for cls in (ChowLiuTree, Vocabulary, DescriptorBinarizer):
        assert cls._get_param_names() == BaseEstimator._get_param_names.__func__(cls)


def test_repr_shows_changed_parameters_only():
    assert repr(_Leaf()) == "_Leaf()"
    assert repr(_Leaf(tol=float("nan"))) == "_Leaf()"  # NaN equals a NaN default
    assert repr(_Leaf(alpha=2, names=("a", "b"))) == "_Leaf(alpha=2)"
    assert repr(_Outer(_Leaf(alpha=3))) == "_Outer(inner=_Leaf(alpha=3))"
    assert repr(ChowLiuTree()) == "ChowLiuTree()"
    assert repr(DescriptorBinarizer(mode="median")) == "DescriptorBinarizer(mode='median')"
    assert (repr(Vocabulary(n_words=3, random_state=0, max_iter=5))
            == "Vocabulary(max_iter=5, n_words=3, random_state=0)")


def test_tags_equal_scikit_learns():
    class SkEstimator(BaseEstimator):
        pass

    class SkTransformer(TransformerMixin, BaseEstimator):
        pass

    plain, transformer = get_tags(SkEstimator()), get_tags(SkTransformer())
    assert plain != transformer  # the comparison below can tell them apart
    for est in (_Leaf(), ChowLiuTree(), Vocabulary()):
        assert get_tags(est) == plain, est
    for est in (_Bits(), DescriptorBinarizer()):
        assert get_tags(est) == transformer, est


def test_default_fit_transform_passes_y_only_when_given():
    X = _descriptors()
    t = _Bits(shift=0.5)
    np.testing.assert_array_equal(t.fit_transform(X), (X > 0.5).astype(np.uint8))
    assert t.y_seen_ is False
    t.fit_transform(X, np.zeros(len(X)))
    assert t.y_seen_ is True


# -------------------------------------------- scikit-learn's tools on fabplace's estimators
@pytest.mark.parametrize("est", [
    ChowLiuTree(smoothing_eps=0.02, mst_backend="dense"),
    Vocabulary(n_words=7, metric="euclidean", random_state=3),
    DescriptorBinarizer(mode="median", n_bins=6),
])
def test_clone_round_trips(est):
    twin = clone(est)
    assert type(twin) is type(est) and twin is not est
    assert repr(twin) == repr(est) != f"{type(est).__name__}()"
    assert twin.get_params() == est.get_params()


def test_clone_deep_copies_a_random_state_object():
    rng = np.random.RandomState(3)
    twin = clone(Vocabulary(random_state=rng))
    assert isinstance(twin.random_state, np.random.RandomState) and twin.random_state is not rng
    assert twin.random_state.randint(1 << 30) == rng.randint(1 << 30)


def test_clone_of_a_fitted_binarizer_is_unfitted_and_keeps_set_output():
    binz = DescriptorBinarizer(n_bins=3).fit(_descriptors()).set_output(transform="default")
    twin = clone(binz)
    assert not hasattr(twin, "n_bits_") and hasattr(binz, "n_bits_")
    assert twin._sklearn_output_config == {"transform": "default"}


def test_pipeline_binarizer_then_tree_fits_as_the_two_steps_do():
    X = _descriptors(60, 4, seed=1)
    pipe = Pipeline([("bin", DescriptorBinarizer(n_bins=3)), ("tree", ChowLiuTree())])
    pipe.set_params(bin__mode="quantile_onehot", tree__smoothing_eps=0.05)
    pipe.fit(X)
    bits = DescriptorBinarizer(n_bins=3).fit_transform(X)
    tree = ChowLiuTree(smoothing_eps=0.05).fit(bits)
    np.testing.assert_array_equal(pipe[:-1].transform(X), bits)
    np.testing.assert_array_equal(pipe[-1].parent_, tree.parent_)
    np.testing.assert_array_equal(pipe[-1].p_given_parent_present_, tree.p_given_parent_present_)
    assert pipe.get_params()["tree__smoothing_eps"] == 0.05
    assert "DescriptorBinarizer(n_bins=3)" in repr(pipe)
    # Pipeline.set_output asks every transforming step for set_output
    assert pipe.set_output(transform="default") is pipe
    assert isinstance(pipe[:-1].transform(X), np.ndarray)


def test_grid_search_sets_nested_parameters_on_clones():
    X = _descriptors(60, 4, seed=2)
    pipe = Pipeline([("bin", DescriptorBinarizer()), ("tree", ChowLiuTree())])

    def mean_log_joint(est, X, y=None):
        return float(est[-1].log_joint(est[:-1].transform(X)).mean())

    search = GridSearchCV(pipe, {"bin__n_bins": [2, 3], "tree__smoothing_eps": [0.01, 0.1]},
                          scoring=mean_log_joint, cv=2, n_jobs=1, error_score="raise").fit(X)
    assert len(search.cv_results_["params"]) == 4
    assert search.best_estimator_[0].n_bins == search.best_params_["bin__n_bins"]
    assert pipe[0].n_bins == 4 and not hasattr(pipe[0], "n_bits_")  # the original untouched


def test_set_output_default_and_errors():
    binz = DescriptorBinarizer().fit(_descriptors())
    X = _descriptors(5)
    ref = binz.transform(X)
    assert binz.set_output() is binz and not hasattr(binz, "_sklearn_output_config")
    assert binz.set_output(transform="default") is binz
    out = binz.transform(X)
    assert type(out) is np.ndarray and out.dtype == np.uint8
    np.testing.assert_array_equal(out, ref)
    with pytest.raises(ValueError, match="must be one of"):
        binz.set_output(transform="arrow")


def _fake_pandas(monkeypatch):
    # pandas is not a dependency; a stand-in records how the DataFrame was built
    made = []

    class DataFrame:
        def __init__(self, data, index=None, columns=None):
            made.append((data, index, columns))

    class Series:
        pass

    monkeypatch.setitem(__import__("sys").modules, "pandas",
                        types.SimpleNamespace(DataFrame=DataFrame, Series=Series))
    return made, DataFrame


def test_set_output_pandas_builds_a_frame_named_by_feature_names(monkeypatch):
    made, DataFrame = _fake_pandas(monkeypatch)
    binz = DescriptorBinarizer(n_bins=2).fit(_descriptors(40, 2))
    X = _descriptors(3, 2)
    ref = binz.transform(X)
    out = binz.set_output(transform="pandas").transform(X)
    assert isinstance(out, DataFrame) and len(made) == 1
    data, index, columns = made[0]
    np.testing.assert_array_equal(data, ref)
    assert index is None and columns == list(binz.get_feature_names_out())
    assert columns[:2] == ["x0_bin0", "x0_bin1"]


def test_global_transform_output_applies_when_set_output_was_not_called(monkeypatch):
    made, DataFrame = _fake_pandas(monkeypatch)
    binz = DescriptorBinarizer(n_bins=2).fit(_descriptors(40, 2))
    with sklearn.config_context(transform_output="pandas"):
        assert isinstance(binz.transform(_descriptors(3, 2)), DataFrame)
        # an explicit "default" wins over the global setting
        assert type(binz.set_output(transform="default").transform(_descriptors(3, 2))) is np.ndarray
    assert len(made) == 1
