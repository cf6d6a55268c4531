import json
import re

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from scipy.stats import multivariate_normal

from service.experience.gmm import QuaternionGMM, WeightedGMM, exp_map, karcher_mean, log_map
from service.scene.geometry import quat_angle


def _clusters(rng, centres, n_each, scale):
    return np.concatenate([c + scale * rng.standard_normal((n_each, len(c))) for c in centres])


def _angles(q, q_ref):
    return 2.0 * np.arccos(np.clip(np.abs(q @ q_ref), 0.0, 1.0))


def _rotations_near(q0, n, std, rng):
    """(n, 4) unit quaternions q0 * exp(v), v ~ N(0, std^2 I) rotation vectors."""
    return (Rotation.from_quat(q0) * Rotation.from_rotvec(std * rng.standard_normal((n, 3)))).as_quat()


@pytest.mark.parametrize("k", [1, 2, 3])
def test_weighted_em_equals_em_on_repeated_data(k):
    rng = np.random.default_rng(0)
    x = _clusters(rng, [np.zeros(3), np.array([0.05, 0.0, 0.0]), np.array([0.0, 0.05, 0.02])], 20, 0.01)
    counts = rng.integers(1, 5, size=len(x))
    weighted = WeightedGMM.fit(x, counts.astype(float), k, seed=3)
    repeated = WeightedGMM.fit(np.repeat(x, counts, axis=0), None, k, seed=3)
    assert weighted.converged and repeated.converged
    assert weighted.n_iter == repeated.n_iter
    np.testing.assert_allclose(weighted.weights, repeated.weights, rtol=0, atol=1e-9)
    np.testing.assert_allclose(weighted.means, repeated.means, rtol=0, atol=1e-9)
    np.testing.assert_allclose(weighted.covariances, repeated.covariances, rtol=0, atol=1e-11)


def test_weight_scale_does_not_change_the_fit():
    rng = np.random.default_rng(1)
    x = _clusters(rng, [np.zeros(3), np.ones(3)], 30, 0.1)
    w = rng.uniform(0.0, 1.0, len(x))
    a, b = WeightedGMM.fit(x, w, 2, seed=0), WeightedGMM.fit(x, 7.5 * w, 2, seed=0)
    np.testing.assert_allclose(a.means, b.means, atol=1e-12)
    assert a.bic(x, w) == pytest.approx(b.bic(x, 7.5 * w))


def test_heavily_weighted_mode_dominates():
    rng = np.random.default_rng(2)
    x = _clusters(rng, [np.zeros(3), np.full(3, 1.0)], 100, 0.05)
    w = np.r_[np.ones(100), np.full(100, 0.01)]
    g = WeightedGMM.fit(x, w, 2, seed=0)
    near_origin = np.linalg.norm(g.sample(2000, np.random.default_rng(0)), axis=1) < 0.5
    assert abs(near_origin.mean() - 1 / 1.01) < 0.03


def test_log_pdf_matches_scipy_for_one_component():
    rng = np.random.default_rng(3)
    x = rng.standard_normal((50, 3)) @ np.diag([1.0, 0.5, 0.2])
    g = WeightedGMM.fit(x, None, 1)
    expected = multivariate_normal(g.means[0], g.covariances[0]).logpdf(x)
    np.testing.assert_allclose(g.log_pdf(x), expected, rtol=1e-10)


def test_sample_matches_the_model_and_is_seeded():
    g = WeightedGMM(weights=np.array([0.25, 0.75]), means=np.array([[0.0, 0.0], [4.0, 0.0]]),
                    covariances=np.array([np.eye(2) * 0.01, np.array([[0.04, 0.01], [0.01, 0.02]])]))
    s = g.sample(20000, np.random.default_rng(0))
    assert s.shape == (20000, 2)
    np.testing.assert_array_equal(s, g.sample(20000, np.random.default_rng(0)))
    right = s[:, 0] > 2.0
    assert right.mean() == pytest.approx(0.75, abs=0.01)
    np.testing.assert_allclose(np.cov(s[right].T), g.covariances[1], atol=2e-3)


def test_bic_picks_two_on_bimodal_data_and_one_on_a_gaussian():
    rng = np.random.default_rng(4)
    bimodal = _clusters(rng, [np.zeros(3), np.array([0.1, 0.0, 0.05])], 150, 0.01)
    w = rng.uniform(0.2, 1.0, len(bimodal))
    assert WeightedGMM.fit_bic(bimodal, w, seed=0).n_components == 2
    assert WeightedGMM.fit_bic(rng.standard_normal((300, 3)) * 0.01, None, seed=0).n_components == 1


def test_zero_weight_samples_are_ignored():
    rng = np.random.default_rng(5)
    x = rng.standard_normal((40, 3))
    w = np.r_[np.ones(20), np.zeros(20)]
    a = WeightedGMM.fit(x, w, 2, seed=1)
    b = WeightedGMM.fit(x[:20], None, 2, seed=1)
    np.testing.assert_allclose(a.means, b.means, atol=1e-10)


def test_round_trip_through_json():
    rng = np.random.default_rng(6)
    g = WeightedGMM.fit(_clusters(rng, [np.zeros(3), np.ones(3)], 40, 0.1), None, 2)
    back = WeightedGMM.from_dict(json.loads(json.dumps(g.to_dict())))
    for name in ("weights", "means", "covariances"):
        np.testing.assert_array_equal(getattr(back, name), getattr(g, name))
    q = QuaternionGMM.fit(_rotations_near([0, 0, 0, 1], 50, 0.2, rng), None, 1)
    qb = QuaternionGMM.from_dict(json.loads(json.dumps(q.to_dict())))
    np.testing.assert_array_equal(qb.mean, q.mean)
    np.testing.assert_array_equal(qb.tangent.covariances, q.tangent.covariances)


def _valid_dict():
    return {"weights": [0.5, 0.5], "means": [[0.0, 0.0, 0.0], [1.0, 1.0, 1.0]],
            "covariances": [np.eye(3).tolist(), (0.1 * np.eye(3)).tolist()]}


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d.update(weights=[0.5, 0.4]), "weights"),
    (lambda d: d.update(weights=[1.5, -0.5]), "weights"),
    (lambda d: d["means"][1].__setitem__(0, float("nan")), "means"),
    (lambda d: d["covariances"][1][2].__setitem__(2, -0.1), "covariances[1]"),
    (lambda d: d["covariances"][0][0].__setitem__(1, 0.5), "covariances[0]"),
    (lambda d: d["covariances"][0][1].__setitem__(1, float("inf")), "covariances"),
    (lambda d: d.update(covariances=[np.eye(3).tolist()]), "covariances"),
    (lambda d: d.pop("means"), "means"),
])
def test_validate_rejects_bad_models(mutate, field):
    WeightedGMM.from_dict(_valid_dict()).validate()
    d = _valid_dict()
    mutate(d)
    with pytest.raises(ValueError, match="^" + re.escape(field) + ":"):
        WeightedGMM.from_dict(d)


def test_quaternion_validate_names_the_field():
    good = {"mean": [0.0, 0.0, 0.0, 1.0], "tangent": _valid_dict()}
    QuaternionGMM.from_dict(good)
    with pytest.raises(ValueError, match="^mean:"):
        QuaternionGMM.from_dict({**good, "mean": [0.0, 0.0, 0.0, 2.0]})
    with pytest.raises(ValueError, match=r"^tangent\.weights:"):
        QuaternionGMM.from_dict({**good, "tangent": {**_valid_dict(), "weights": [0.2, 0.2]}})
    with pytest.raises(ValueError, match=r"^tangent\.means:"):
        QuaternionGMM.from_dict({**good, "tangent": {"weights": [1.0], "means": [[0.0, 0.0]],
                                                     "covariances": [np.eye(2).tolist()]}})


def test_log_and_exp_maps_are_inverse_and_measure_the_rotation_angle():
    rng = np.random.default_rng(7)
    q_ref = Rotation.random(random_state=1).as_quat()
    q = Rotation.random(200, random_state=2).as_quat()
    v = log_map(q_ref, q)
    assert np.all(np.linalg.norm(v, axis=1) <= np.pi + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), [quat_angle(q_ref, qi) for qi in q], atol=1e-9)
    back = exp_map(q_ref, v)
    np.testing.assert_allclose(np.abs(np.sum(back * q, axis=1)), 1.0, atol=1e-12)
    np.testing.assert_allclose(log_map(q_ref, -q), v, atol=1e-12)
    np.testing.assert_allclose(exp_map(q_ref, np.zeros((1, 3)))[0], q_ref, atol=1e-15)
    small = 1e-9 * rng.standard_normal((5, 3))
    np.testing.assert_allclose(log_map(q_ref, exp_map(q_ref, small)), small, atol=1e-15)


def test_karcher_mean_of_symmetric_data_is_the_centre():
    q0 = Rotation.from_euler("xyz", [0.3, -0.2, 1.0]).as_quat()
    offsets = Rotation.from_rotvec(0.4 * np.r_[np.eye(3), -np.eye(3)])
    q = (Rotation.from_quat(q0) * offsets).as_quat()
    assert quat_angle(karcher_mean(q, np.ones(6)), q0) < 1e-9


def test_quaternion_gmm_samples_are_unit_and_concentrate_on_the_weighted_mode():
    rng = np.random.default_rng(8)
    qa = Rotation.from_euler("xyz", [0.5, 0.1, -0.3]).as_quat()
    qb = Rotation.from_euler("xyz", [-1.0, 1.2, 2.0]).as_quat()
    q = np.r_[_rotations_near(qa, 150, 0.05, rng), _rotations_near(qb, 150, 0.05, rng)]
    w = np.r_[np.ones(150), np.full(150, 0.02)]
    g = QuaternionGMM.fit_bic(q, w, seed=0)
    s = g.sample(3000, np.random.default_rng(1))
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 1.0, atol=1e-12)
    assert np.all(s @ g.mean >= 0)
    assert np.mean(_angles(s, qa) < 0.3) == pytest.approx(1 / 1.02, abs=0.02)


def test_quaternion_gmm_handles_data_straddling_the_sign_seam():
    rng = np.random.default_rng(9)
    # A rotation of pi about z has w = 0: its neighbours fall on both sides of the w = 0 seam.
    q0 = np.array([0.0, 0.0, 1.0, 0.0])
    q = _rotations_near(q0, 400, 0.1, rng)
    q[::2] *= -1.0
    g = QuaternionGMM.fit(q, rng.uniform(0.5, 1.0, len(q)), 1, seed=0)
    assert quat_angle(g.mean, q0) < 0.03
    assert np.all(np.linalg.eigvalsh(g.tangent.covariances[0]) < 0.02)
    s = g.sample(2000, np.random.default_rng(2))
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 1.0, atol=1e-12)
    assert np.percentile(_angles(s, q0), 95) < 0.35


def test_a_model_within_the_upload_tolerance_samples():
    d = _valid_dict()
    d["weights"] = [0.5, 0.5 + 5e-7]
    g = WeightedGMM.from_dict(d)
    assert g.sample(10, np.random.default_rng(0)).shape == (10, 3)
