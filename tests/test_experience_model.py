import copy
import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from service.experience.experience import EXPERIENCE_FORMAT, Experience, RiskCell
from service.experience.gmm import QuaternionGMM, WeightedGMM
from service.scene.features import SceneFeatures

SIZE = 0.05


def _cell(index, rng):
    center = (np.asarray(index) + 0.5) * SIZE
    p = center + np.repeat([[-0.01, 0, 0], [0.01, 0, 0]], 30, axis=0) + 0.002 * rng.standard_normal((60, 3))
    q = (Rotation.from_euler("z", index[0]) * Rotation.from_rotvec(0.1 * rng.standard_normal((60, 3)))).as_quat()
    w = rng.uniform(0.0, 1.0, 60)
    return RiskCell(index=index, center=center, size=SIZE, score=0.31, val=0.4, conn=0.25, obs=0.12,
                    position_gmm=WeightedGMM.fit(p, w, 2, seed=0),
                    orientation_gmm=QuaternionGMM.fit(q, w, 1, seed=0))


@pytest.fixture(scope="module")
def experience():
    rng = np.random.default_rng(0)
    grid = (rng.random((16, 16)) < 0.2).astype(np.uint8)
    features = SceneFeatures(p_obs=0.21, grid=grid, d_ave=math.inf, hu=rng.standard_normal(7),
                             v_b1=np.array([0.0, 0.6, -0.8]), v_b2=np.array([0.0, 0.0, 1.0]), is_complex=True)
    return Experience(id="exp-17", robot="panda", source_scene_id="orchard-0042", features=features,
                      cells=(_cell((0, 0, 0), rng), _cell((1, 0, 0), rng), _cell((1, 2, -1), rng)))


def test_round_trip_is_lossless(experience):
    doc = experience.to_dict()
    text = json.dumps(doc, allow_nan=False)
    back = Experience.from_dict(json.loads(text))
    assert back.to_dict() == doc
    assert back.features.d_ave == math.inf and doc["features"]["d_ave"] is None
    assert back.features.grid.dtype == np.uint8
    np.testing.assert_array_equal(back.features.grid, experience.features.grid)
    for a, b in zip(back.cells, experience.cells):
        assert a.index == b.index
        np.testing.assert_array_equal(a.position_gmm.covariances, b.position_gmm.covariances)
        np.testing.assert_array_equal(a.orientation_gmm.mean, b.orientation_gmm.mean)
        np.testing.assert_array_equal(a.orientation_gmm.sample(5, np.random.default_rng(1)),
                                      b.orientation_gmm.sample(5, np.random.default_rng(1)))


def test_bad_format_tag_is_rejected(experience):
    doc = experience.to_dict()
    for tag in ("pickbrain.experience/2", "pickbrain.scene/1", None):
        with pytest.raises(ValueError, match="^format:"):
            Experience.from_dict({**doc, "format": tag})
    assert doc["format"] == EXPERIENCE_FORMAT


@pytest.mark.parametrize("mutate, field", [
    (lambda d: d["cells"][1]["position_gmm"].update(weights=[0.9, 0.2]), "cells[1].position_gmm.weights"),
    (lambda d: d["cells"][2]["orientation_gmm"]["tangent"]["covariances"][0][0].__setitem__(0, -1.0),
     "cells[2].orientation_gmm.tangent.covariances[0]"),
    (lambda d: d["cells"][0]["orientation_gmm"].update(mean=[0.0, 0.0, 0.0, 3.0]), "cells[0].orientation_gmm.mean"),
    (lambda d: d["cells"][0].update(size=0.0), "cells[0].size"),
    (lambda d: d["cells"][0].update(val=1.5), "cells[0].val"),
    (lambda d: d["cells"][0].pop("position_gmm"), "cells[0].position_gmm"),
    (lambda d: d["cells"][2].update(index=[0, 0, 0]), "cells[2].index"),
    (lambda d: d["features"].update(hu=[1.0] * 6), "features.hu"),
    (lambda d: d["features"].update(v_b1=[1.0, 1.0, 0.0]), "features.v_b1"),
    (lambda d: d.update(robot="ur5-imaginary"), "robot"),
    (lambda d: d.update(id="has spaces"), "id"),
])
def test_validate_names_the_bad_field(experience, mutate, field):
    doc = copy.deepcopy(experience.to_dict())
    mutate(doc)
    with pytest.raises(ValueError) as err:
        Experience.from_dict(doc)
    assert str(err.value).startswith(field + ":"), str(err.value)


def test_cell_lookup(experience):
    first, second, third = experience.cells
    assert experience.cell_of(np.array([0.01, 0.02, 0.03])) is first
    assert experience.cell_of(np.array([0.06, 0.01, 0.01])) is second
    assert experience.cell_of(np.array([SIZE, 0.01, 0.01])) in (first, second)
    assert experience.cell_of(np.array([0.06, 0.11, -0.01])) is third
    assert experience.cell_of(np.array([0.2, 0.0, 0.0])) is None
    assert experience.cell_of(np.array([-1e-6, 0.01, 0.01])) is None
    assert Experience(id="e", robot="panda", source_scene_id="s", features=experience.features,
                      cells=()).cell_of(np.zeros(3)) is None
