import numpy as np
import pytest

from service.experience.similarity import FeatureIndex, SimilarityWeights, _top_indices, feature_vector, similarity
from service.scene.features import SceneFeatures


def _unit(v):
    return v / np.linalg.norm(v)


def _features(rng, hu=None):
    return SceneFeatures(
        p_obs=float(rng.uniform(0.0, 0.5)),
        grid=np.zeros((8, 8), np.uint8),
        d_ave=float(rng.uniform(1.0, 5.0)),
        hu=rng.normal(0.0, 3.0, 7) if hu is None else hu,
        v_b1=_unit(rng.standard_normal(3)),
        v_b2=_unit(rng.standard_normal(3)),
        is_complex=False,
    )


def _brute_force(features, query, weights):
    return sorted(((similarity(query, f, weights), i) for i, f in enumerate(features)), reverse=True)


def test_identical_features_have_similarity_one():
    rng = np.random.default_rng(0)
    f = _features(rng)
    assert similarity(f, f) == pytest.approx(1.0, abs=1e-12)
    empty = _features(rng, hu=np.zeros(7))
    assert similarity(empty, empty) == pytest.approx(1.0, abs=1e-12)
    index = FeatureIndex()
    index.add("a", f)
    assert index.top_k(f, 1)[0].similarity == pytest.approx(1.0, abs=1e-6)


def test_similarity_follows_the_paper_formula():
    rng = np.random.default_rng(1)
    a, b = _features(rng), _features(rng)
    w = SimilarityWeights(0.4, 0.1, 0.1, 0.4)
    cos = a.hu @ b.hu / np.linalg.norm(a.hu) / np.linalg.norm(b.hu)
    expected = 0.4 * cos + 0.1 * a.v_b1 @ b.v_b1 + 0.1 * a.v_b2 @ b.v_b2 + 0.4 * (1 - abs(a.p_obs - b.p_obs))
    assert similarity(a, b, w) == pytest.approx(expected, abs=1e-12)
    assert similarity(a, b, w) == pytest.approx(similarity(b, a, w), abs=1e-15)


def test_weights_must_sum_to_one():
    with pytest.raises(ValueError):
        SimilarityWeights(0.3, 0.3, 0.3, 0.3)
    with pytest.raises(ValueError):
        SimilarityWeights(1.2, -0.2, 0.0, 0.0)


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("k", [1, 5, 300, 1000])
def test_top_k_equals_brute_force_ranking(dtype, k):
    rng = np.random.default_rng(2)
    features = [_features(rng) for _ in range(300)]
    features[17] = _features(rng, hu=np.zeros(7))
    weights = SimilarityWeights(0.25, 0.25, 0.2, 0.3)
    index = FeatureIndex(weights, dtype=dtype, capacity=4)
    index.add_many([f"e{i}" for i in range(len(features))], features)
    for query in [_features(rng) for _ in range(5)] + [_features(rng, hu=np.zeros(7))]:
        expected = _brute_force(features, query, weights)[:k]
        got = index.top_k(query, k)
        assert len(got) == min(k, len(features))
        assert [m.id for m in got] == [f"e{i}" for _, i in expected]
        np.testing.assert_allclose([m.similarity for m in got], [s for s, _ in expected], atol=1e-5)


def test_empty_index_returns_nothing():
    index = FeatureIndex()
    assert index.top_k(_features(np.random.default_rng(3)), 5) == []
    assert len(index) == 0
    with pytest.raises(ValueError):
        index.top_k(_features(np.random.default_rng(3)), 0)


def test_remove_and_replace():
    rng = np.random.default_rng(4)
    features = [_features(rng) for _ in range(50)]
    index = FeatureIndex(dtype=np.float64)
    index.add_many([f"e{i}" for i in range(50)], features)
    query = features[10]
    assert index.top_k(query, 1)[0].id == "e10"
    index.remove("e10")
    index.remove("e49")
    assert "e10" not in index and len(index) == 48
    kept = [i for i in range(50) if i not in (10, 49)]
    expected = _brute_force([features[i] for i in kept], query, SimilarityWeights())
    assert [m.id for m in index.top_k(query, 48)] == [f"e{kept[i]}" for _, i in expected]
    with pytest.raises(KeyError):
        index.remove("e10")
    index.add("e3", query)
    assert len(index) == 48
    assert index.top_k(query, 1)[0].id == "e3"
    np.testing.assert_allclose(index.matrix[index.ids.index("e3")], feature_vector(query))
    for i in kept:
        index.remove(f"e{i}")
    assert index.top_k(query, 3) == []


def test_non_finite_features_are_rejected():
    rng = np.random.default_rng(5)
    bad = _features(rng, hu=np.full(7, np.nan))
    with pytest.raises(ValueError, match="features"):
        FeatureIndex().add("x", bad)


def test_top_k_on_a_base_larger_than_a_chunk():
    rng = np.random.default_rng(6)
    features = [_features(rng) for _ in range(5000)]
    index = FeatureIndex(dtype=np.float64)
    index.add_many([str(i) for i in range(len(features))], features)
    query = _features(rng)
    expected = _brute_force(features, query, SimilarityWeights())
    for k in (2, 3, 7, 50):
        assert [m.id for m in index.top_k(query, k)] == [str(i) for _, i in expected[:k]]


def test_top_indices_matches_a_full_sort_including_ties():
    rng = np.random.default_rng(7)
    for n in (1, 5, 1024, 4096, 10000):
        s = rng.integers(0, 50, n).astype(float)
        for k in (1, 2, 4, 5, 100, n + 3):
            got = _top_indices(s, k)
            assert len(got) == min(k, n) and len(set(got.tolist())) == len(got)
            np.testing.assert_array_equal(s[got], np.sort(s)[::-1][: min(k, n)])
