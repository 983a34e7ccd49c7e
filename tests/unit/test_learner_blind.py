"""The learner cannot see the truth, part one (the process itself:
tests/nodes/test_learner_process_blind.py): the belief the map serves for a head with bent
whiskers carries no bend and differs from the truth exactly where its morph says, and the
learner's config has no field that could point it at the truth's array file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import get_args

import numpy as np
import pytest
from fake_rig import KeepingRuntime

from bellabot.common.science.belief import Belief, morph_stream
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.morph import MorphParams, MorphType, morphed_bases
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.messages import BeliefMsg
from bellabot.services.learner.service import LearnerConfig
from bellabot.services.map.service import MapConfig, MapService

# Whisker 8 of the shipped head is bent 18 mm; the test's head bends whisker 3 (inner) and
# whisker 15 (outer) as well.
EXTRA_BENDS = {3: (6.0, [0.0, 1.0, 0.0]), 15: (11.0, [1.0, 0.0, 0.0])}
MORPHS = [None, *MorphType]
SEED = 13
MORPH_PARAMS = MorphParams(jitter_mm=17.0)


@pytest.fixture(scope="module")
def bent_head(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shipped head with two more bent whiskers, as an array file (JSON)."""
    spec = load_array_spec().model_dump(mode="json")
    for whisker in spec["whiskers"]:
        if whisker["id"] in EXTRA_BENDS:
            size, towards = EXTRA_BENDS[whisker["id"]]
            rest = np.array(whisker["rest_direction"])
            direction = np.array(towards) - np.dot(towards, rest) * rest
            whisker["bend_mm"] = size
            whisker["bend_direction"] = (direction / np.linalg.norm(direction)).tolist()
    path = tmp_path_factory.mktemp("head") / "bent_head.json"
    path.write_text(json.dumps(spec))
    return path


@pytest.mark.parametrize("morph", MORPHS, ids=["none", *(m.name for m in MorphType)])
def test_the_served_belief_of_a_bent_head_is_straight_and_differs_only_where_the_morph_says(
    bent_head: Path, morph: MorphType | None
) -> None:
    truth = load_array_spec(bent_head)
    assert sum(w.bend_mm > 0 for w in truth.whiskers) == 3, "the head is bent in three places"
    service = MapService(
        KeepingRuntime("blind", "bellabot.test"),
        MapConfig(array=bent_head, morph=morph, seed=SEED, morph_params=MORPH_PARAMS),
    )
    served = decode(encode(service.on_belief()), BeliefMsg).belief
    head = served.head
    assert not WhiskerArray.from_spec(head).bends.any()
    assert all(w.bend_mm == 0.0 and w.bend_direction == [0.0, 0.0, 0.0] for w in head.whiskers)
    assert served.assumed().bends.shape == (truth.whisker_count, 3)
    assert not served.assumed().bends.any()
    # The head's own figures are the truth's; the whiskers differ in their bends and, where a
    # morph is set, in their bases: by exactly the morph drawn from the seed.
    for field in ("name", "whisker_count", "whisk_range_deg", "orient_depth_mm"):
        assert getattr(head, field) == getattr(truth, field), field
    array = WhiskerArray.from_spec(truth)
    expected_bases = (
        array.bases
        if morph is None
        else morphed_bases(array, morph, MORPH_PARAMS, morph_stream(SEED))
    )
    np.testing.assert_array_equal(served.assumed().bases, expected_bases)
    if morph is not None:
        assert not np.allclose(served.assumed().bases, array.bases), "the morph moved the bases"
    for believed, real in zip(head.whiskers, truth.whiskers, strict=True):
        kept = {"id", "circle", "rest_direction", "whisk_axis", "length_mm"}
        assert {f: getattr(believed, f) for f in kept} == {f: getattr(real, f) for f in kept}
    # The head, and where the map writes a contact (at the tip or its radius): nothing of the
    # morph, seed or file travels.
    assert set(served.model_dump()) == {"head", "radial"}


def test_an_unmorphed_belief_is_built_from_the_spec_and_is_not_the_truth_object(
    bent_head: Path,
) -> None:
    """Without a morph the bases are the truth's, but the head is a new value: changing the
    truth afterwards changes nothing the learner was handed."""
    truth = load_array_spec(bent_head)
    belief = Belief.of(truth, None)
    assert belief.head is not truth
    assert all(b is not t for b, t in zip(belief.head.whiskers, truth.whiskers, strict=True))
    before = belief.model_dump(mode="json")
    truth.whiskers[7].base_mm[0] += 50.0
    assert belief.model_dump(mode="json") == before


def test_the_learner_config_names_no_file_but_its_own_state() -> None:
    """No field of the learner's config can point it at an array file (the truth): its only
    paths are its weights' checkpoint and its state folder, and the fields that once named the
    array are refused."""
    paths = {
        name
        for name, field in LearnerConfig.model_fields.items()
        if field.annotation is Path or Path in get_args(field.annotation)
    }
    assert paths == {"state_file", "state_dir"}
    assert not any("array" in name or "truth" in name for name in LearnerConfig.model_fields)
    with pytest.raises(ValueError, match="array"):
        LearnerConfig.model_validate({"array": str(load_array_spec.__defaults__[0])})
