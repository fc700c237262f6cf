"""Simulated subjects: reproducible identities, twins closer than strangers, the labelled expression set."""

import collections

import numpy as np
import pytest

from facescan.errors import FacescanError
from facescan.sim.subjects import (MOUTH_OPEN_JAW, N_PROBE_EXPRESSIONS, STRENGTHS, draw_subject, expression_displacement_mm,
                          select_expressions, standard_expressions, twin_of)


def test_subject_is_reproducible_from_its_seed():
    a, b, c = draw_subject(7), draw_subject(7), draw_subject(8)
    assert a.identity.shape == (100,)
    np.testing.assert_array_equal(a.identity, b.identity)
    assert not np.allclose(a.identity, c.identity)
    # N(0, 1) per mode: a sample of 100 has mean near 0 and std near 1.
    assert abs(a.identity.mean()) < 0.4 and 0.7 < a.identity.std() < 1.3


def test_twin_is_reproducible_and_marked():
    base = draw_subject(3)
    t1, t2 = twin_of(base, 103), twin_of(base, 103)
    np.testing.assert_array_equal(t1.identity, t2.identity)
    assert t1.twin_seed == 3 and t1.is_twin and not base.is_twin
    assert not np.allclose(t1.identity, base.identity)


def test_twins_are_closer_than_strangers_but_distinct(face_model):
    face = slice(0, face_model.narrow_face_last_vertex + 1)
    twin_d, stranger_d = [], []
    for i in range(6):
        a = draw_subject(i)
        va = face_model.shape(a.identity)[face]
        twin_d.append(np.linalg.norm(va - face_model.shape(twin_of(a, 100 + i).identity)[face], axis=1).mean())
        stranger_d.append(np.linalg.norm(va - face_model.shape(draw_subject(200 + i).identity)[face], axis=1).mean())
    assert max(twin_d) < min(stranger_d)
    assert np.mean(twin_d) < 0.4 * np.mean(stranger_d)
    assert min(twin_d) > 0.3  # mm: above the scanner's 0.2 mm depth noise


def test_bad_seeds_are_refused():
    for seed in (-1, 1.5, "3", None, True):
        with pytest.raises(FacescanError):
            draw_subject(seed)
    with pytest.raises(FacescanError, match="seed of its own"):
        twin_of(draw_subject(4), 4)


def test_standard_expression_set_is_labelled(face_model):
    expressions = standard_expressions()
    assert len(expressions) == 1 + N_PROBE_EXPRESSIONS == 27
    assert expressions[0].name == "neutral" and expressions[0].weights == {} and expressions[0].strength == "neutral"
    probes = expressions[1:]
    assert len({e.name for e in expressions}) == 27
    for e in probes:
        assert e.weights, e.name
        for blendshape, w in e.weights.items():
            face_model.expression_index(blendshape)  # raises on an unknown name
            assert 0.0 < w <= 1.0
        jaw = e.weights.get("jawOpen", 0.0)
        assert e.mouth_open == (jaw >= MOUTH_OPEN_JAW)
        assert jaw == 0.0 or jaw >= MOUTH_OPEN_JAW  # no ambiguous half-open mouths
    n_open = sum(e.mouth_open for e in probes)
    assert n_open >= len(probes) / 3
    counts = collections.Counter(e.strength for e in probes)
    assert set(counts) == set(STRENGTHS) and min(counts.values()) >= 4
    assert any(len(e.weights) >= 3 for e in probes)  # mixtures, not only single blendshapes
    # Asymmetric expressions are present (left and right weights differ).
    assert any(e.weights.get("mouthSmile_L", 0) != e.weights.get("mouthSmile_R", 0) for e in probes)
    mean = {s: np.mean([expression_displacement_mm(face_model, e.weights) for e in probes if e.strength == s])
            for s in STRENGTHS}
    assert mean["mild"] < mean["moderate"] < mean["strong"] < mean["extreme"]


def test_expression_prefixes_mix_open_and_closed():
    assert [e.name for e in select_expressions(26)] == [e.name for e in standard_expressions()]
    six = select_expressions(6)
    assert len(six) == 7 and sum(e.mouth_open for e in six) == 2
    assert select_expressions(0)[0].name == "neutral"
    for bad in (27, -1, 2.0):
        with pytest.raises(FacescanError, match="26"):
            select_expressions(bad)
