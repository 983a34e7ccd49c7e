"""No truth on the wire (issue 26): nothing a service other than the emulator receives lets the
truth be rebuilt. The map's belief is the assumed head alone, so a morphed map of one head and
an unmorphed map of another head serve the same bytes (once the belief carried the morph, its
magnitudes, the seed and the array file, and type 4, seed 131 gave back the true bases to
1e-14 mm); no service's code listens on `sim/truth/*` (the orchestrator's active run once
waited on the ball's true position); the emulator's truth is its own config's head."""

from __future__ import annotations

import ast
import json
import logging
import re
from pathlib import Path

import msgpack
import numpy as np
import pytest
from fake_rig import KeepingRuntime

from bellabot.common.config import load_model
from bellabot.common.science.belief import Belief
from bellabot.common.science.geometry import WhiskerArray, load_array_spec
from bellabot.common.science.morph import MorphType
from bellabot.common.wire import topics
from bellabot.common.wire.codec import decode, encode
from bellabot.common.wire.messages import BeliefMsg
from bellabot.common.wire.topics import SERVICES, TRUTH_TOPICS
from bellabot.services.laptop.report import Evidence, MapFlags, run_options
from bellabot.services.launch.demo import DemoOptions, sim_rig_file
from bellabot.services.launch.deployment import host_specs
from bellabot.services.learner.service import LearnerConfig, LearnerService
from bellabot.services.map.service import MapConfig, MapService
from bellabot.services.sim.rig import SimConfig

REPO = Path(__file__).resolve().parents[2]
# Words that would name where a belief came from: any key of the payload spelled so is truth.
SOURCE_KEYS = {"morph", "morph_params", "seed", "array_file", "expand_mm", "rotate_deg"}
SOURCE_KEYS |= {"jitter_mm"}
PORTS = {name: 1 for name in ("abb", "abb_logger", "sensor", "deap", "camera")}


def served(array: Path, morph: MorphType | None, seed: int) -> bytes:
    """The bytes the map service answers on `map/belief` for that config."""
    service = MapService(
        KeepingRuntime("wire", "bellabot.test"), MapConfig(array=array, morph=morph, seed=seed)
    )
    return encode(service.on_belief())


def keys_of(value: object) -> set[str]:
    """Every map key anywhere in a decoded msgpack value."""
    if isinstance(value, dict):
        return {str(k) for k in value} | {k for v in value.values() for k in keys_of(v)}
    if isinstance(value, list):
        return {k for v in value for k in keys_of(v)}
    return set()


def test_the_served_belief_is_the_assumed_head_and_nothing_else(tmp_path: Path) -> None:
    """Read as plain msgpack, as any client could: the belief has two fields, the head and
    whether the map writes a contact at its radius, and no key anywhere says which morph,
    magnitudes, seed or file made it."""
    raw = msgpack.unpackb(served(load_array_spec.__defaults__[0], MorphType(4), 131))
    assert set(raw["belief"]) == {"head", "radial"}
    assert keys_of(raw).isdisjoint(SOURCE_KEYS), keys_of(raw) & SOURCE_KEYS


@pytest.mark.parametrize("morph", list(MorphType), ids=[m.name for m in MorphType])
@pytest.mark.parametrize("seed", [131, 7])
def test_a_morphed_map_and_the_right_map_of_another_head_serve_the_same_bytes(
    morph: MorphType, seed: int
) -> None:
    """The issue's rebuild (type 4, seed 131) is one case: a map morphed from the shipped head
    (whisker 8 bent) answers with the very bytes of the unmorphed map of another rig, whose head
    is straight and stands exactly where the first map assumes (held in memory: an array file's
    unit vectors are re-normalised on reading, an ulp off). The two truths differ by
    centimetres; no function of the message, with any knowledge of how morphs are drawn, can
    tell which one stands."""
    morphed = served(load_array_spec.__defaults__[0], morph, seed)
    other_head = decode(morphed, BeliefMsg).belief.head
    assert encode(BeliefMsg(belief=Belief.of(other_head, None))) == morphed
    truth, other = WhiskerArray.from_spec(load_array_spec()), WhiskerArray.from_spec(other_head)
    moved = np.linalg.norm(truth.bases - other.bases, axis=1)
    assert moved.max() > 10.0, "the two rigs' heads stand apart"
    assert truth.bends.any() and not other.bends.any()


def test_two_seeds_of_a_random_morph_cannot_be_told_apart() -> None:
    """Seeds no longer travel: the bytes differ only where the assumed heads do (the bases), so
    two seeds' maps of the same head differ in nothing but those bases."""
    shipped = load_array_spec.__defaults__[0]
    first, second = (msgpack.unpackb(served(shipped, MorphType(4), s)) for s in (131, 7))
    first["belief"]["head"]["whiskers"] = second["belief"]["head"]["whiskers"] = []
    assert first == second


def test_an_old_belief_with_its_source_fields_still_reads_and_says_it_ignored_them(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """A recording or belief.json of an older map carries morph, its magnitudes, the seed and
    the array file: it reads as the head alone, with one line naming what was ignored."""
    head = Belief.of(load_array_spec(), MorphType(3)).head.model_dump(mode="json")
    old = {
        "head": head,
        "morph": 3,
        "morph_params": {"expand_mm": 30.0, "rotate_deg": 45.0, "jitter_mm": 20.0},
        "seed": 0,
        "array_file": "config/array.toml",
    }
    with caplog.at_level(logging.INFO, logger="bellabot.belief"):
        belief = Belief.model_validate(old)
        message = BeliefMsg.model_validate({"belief": old})
    assert belief.head == message.belief.head == Belief.model_validate({"head": head}).head
    said = [r.getMessage() for r in caplog.records if r.name == "bellabot.belief"]
    assert len(said) == 2, said
    assert all(
        "morph" in line and "seed" in line and "array_file" in line and "ignored" in line
        for line in said
    ), said
    with pytest.raises(ValueError, match="unknown"):
        Belief.model_validate({"head": head, "unknown": 1})


def topic_names(path: Path) -> set[str]:
    """The table's topics a module names (`topics.X`), however it then uses them."""
    tree = ast.parse(path.read_text())
    return {
        node.attr
        for node in ast.walk(tree)
        if isinstance(node, ast.Attribute)
        and isinstance(node.value, ast.Name)
        and node.value.id == "topics"
    }


def imported_names(path: Path) -> set[str]:
    tree = ast.parse(path.read_text())
    return {
        alias.asname or alias.name
        for node in ast.walk(tree)
        if isinstance(node, ast.ImportFrom)
        for alias in node.names
    }


@pytest.mark.parametrize("service", SERVICES)
def test_no_service_names_a_truth_topic_or_its_messages(service: str) -> None:
    """What a service receives is what its code subscribes to or asks: none of it names a
    `sim/truth/*` topic or the messages they carry (read from its modules' syntax trees)."""
    modules = sorted((REPO / "services" / service).glob("*.py"))
    named = {name for path in modules for name in topic_names(path)}
    assert named, f"{service}: no topic found in {modules}"
    truth = {t.name.upper() for t in TRUTH_TOPICS}
    assert named.isdisjoint(truth), f"{service} names {sorted(named & truth)}"
    models = {t.model.__name__ for t in TRUTH_TOPICS if t.model is not None}
    imported = {name for path in modules for name in imported_names(path)}
    assert imported.isdisjoint(models), f"{service} imports {sorted(imported & models)}"


def test_the_truth_topics_are_the_emulators_and_no_service_listens() -> None:
    """The table says so too: every `sim/truth/*` topic is published by the emulator alone and
    lists no service among its subscribers (the ball's true position once listed the
    orchestrator)."""
    assert {t.path for t in TRUTH_TOPICS} == {
        "sim/truth/contact",
        "sim/truth/ball",
        "sim/truth/head",
    }
    for topic in TRUTH_TOPICS:
        assert topic.publishers == ("sim",), topic.name
        said = {s for s in SERVICES if re.search(rf"\b{s}\b", topic.subscribers)}
        assert not said, f"{topic.path} lists {sorted(said)} among its subscribers"
    assert topics.SIM_BALL in TRUTH_TOPICS


def test_the_emulator_asks_no_service_for_its_truth() -> None:
    """The emulator's code never asks for the map's belief (nor any service's answer): its head
    is its own config's."""
    modules = sorted((REPO / "services" / "sim").glob("*.py"))
    named = {name for path in modules for name in topic_names(path)}
    queries = {t.name.upper() for t in topics.TOPICS if t.kind is topics.Kind.QUERY}
    served = {t.name.upper() for t in topics.TOPICS if t.publishers == ("sim",)}
    assert named & queries <= served, named & queries  # its own queryables (fault, flick)
    source = "\n".join(path.read_text() for path in modules)
    assert "fetch_belief" not in source and ".belief(" not in source


def test_the_demos_emulator_runs_the_head_of_the_demos_array(tmp_path: Path) -> None:
    """`demo --array FILE`: the emulator's own config names FILE as its head (it ran the
    shipped head whatever the flag said, while the map and the evaluator took FILE)."""
    spec = load_array_spec().model_dump(mode="json")
    spec["name"] = "another head"
    array = tmp_path / "another.json"
    array.write_text(json.dumps(spec))
    options = DemoOptions(out=tmp_path / "run", array=array)
    host_specs(sim_rig_file(options, PORTS), "localhost", tmp_path / "config")
    sim = load_model(SimConfig, tmp_path / "config" / "sim.json")
    assert sim.array == array
    assert load_array_spec(sim.array).name == "another head"


def test_the_learner_takes_its_tie_break_seed_from_its_own_config() -> None:
    """Active placement's tie-breaks drew from the belief's seed; the seed is the learner's
    own config's now, and the demo hands it the run's."""
    belief = Belief.of(load_array_spec(), MorphType(4), seed=131)
    service = LearnerService(KeepingRuntime("wire"), LearnerConfig(seed=5), belief)
    assert service.placement.rng.bit_generator.seed_seq.entropy == 5
    options = DemoOptions(seed=17)
    learner = LearnerConfig.model_validate(sim_rig_file(options, PORTS).services["learner"])
    assert learner.seed == options.learner_config().seed == 17


def test_report_names_the_runs_morph_and_seed_from_its_own_sources() -> None:
    """A recorded belief gives the report its head only: the morph and seed it names are the
    flags' or the demo's defaults (said), and a flag whose map is not the recorded one is said
    and used."""
    recorded = Belief.of(load_array_spec(), MorphType(3), seed=0)
    evidence = Evidence(Path("run.mcap"), "recording", [], None, belief=recorded)
    quiet = run_options(evidence, MapFlags())
    assert quiet.belief == recorded
    assert (quiet.options.morph, quiet.options.seed) == (MorphType(3), 0)
    assert quiet.notes and "names no morph or seed" in quiet.notes[0]
    same = run_options(evidence, MapFlags(morph=3, seed=0))
    assert same.belief == recorded and same.notes == ()
    other = run_options(evidence, MapFlags(morph=2))
    assert other.belief == Belief.of(load_array_spec(), MorphType(2), seed=0)
    assert other.options.morph == MorphType(2)
    assert other.notes == (
        "--morph 2: the map of morph type 2, seed 0 is not the recording's belief; the flag "
        "is used",
    )
